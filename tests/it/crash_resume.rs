//! A worker process is SIGKILLed mid-training; another worker takes the job over when the
//! lease expires and resumes from the latest checkpoint. With a fixed seed the final weights
//! equal those of an uninterrupted run, bit for bit — also after ten SIGKILLs of a whole
//! `warden serve` process. Also: two workers sharing one PostgreSQL queue never run the same
//! job twice.

use std::process::{Child, Command, Stdio};

use crate::common::*;
use serde_json::json;

const BIN: &str = env!("CARGO_BIN_EXE_warden");

/// A worker process, SIGKILLed when dropped (also when a test fails).
struct Worker(Child);

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `warden worker` on the test's data directory and database, with short lease timings.
fn worker_command(data: &std::path::Path, db_url: &str) -> Command {
    warden_command(&["worker", "--workers", "1"], data, db_url)
}

/// `warden <args>` on the test's data directory and database, with short lease timings.
fn warden_command(args: &[&str], data: &std::path::Path, db_url: &str) -> Command {
    let mut c = Command::new(BIN);
    c.args(args)
        .arg("--data-dir")
        .arg(data)
        .env("WARDEN__STORAGE__DATABASE_URL", db_url)
        .env("WARDEN__JOBS__LEASE_MS", "3000")
        .env("WARDEN__JOBS__HEARTBEAT_MS", "300")
        .env("WARDEN__JOBS__POLL_MS", "50")
        .env("WARDEN__JOBS__PROGRESS_INTERVAL_MS", "20")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null());
    c
}

/// `warden serve`: the API and one worker in one process, on free ports.
fn spawn_server(data: &std::path::Path, db_url: &str) -> Worker {
    let args = ["serve", "--rest-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"];
    let child = warden_command(&args, data, db_url)
        .env("WARDEN__JOBS__WORKERS", "1")
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn warden serve");
    Worker(child)
}

fn spawn_worker(data: &std::path::Path, db_url: &str) -> Worker {
    let child = worker_command(data, db_url)
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn warden worker");
    Worker(child)
}

fn policy_sha(server: &TestServer, policy: &str) -> String {
    let (m, _) = warden::policy::artifact::read_dir(&server.dir.path().join("policies").join(policy)).unwrap();
    m.files[0].sha256.clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkilled_worker_resumes_elsewhere_with_identical_weights() {
    let server = TestServer::start_with(|c| c.jobs.workers = 0).await;
    let db_url = server.warden().config.database_url();
    let ds = upload_generated(&server, "hazard-nav", 4, 7).await;
    let body = json!({"algorithm": "bc-all", "dataset": ds, "seed": 11,
                      "config": {"preset": "tiny", "steps": 20000, "checkpoint_every": 300, "report_every": 10}});
    let (_, a) = server.submit(body.clone()).await;
    let a = a["id"].as_str().unwrap().to_string();

    let first = spawn_worker(server.dir.path(), &db_url);
    // Kill the worker right after it stored its second checkpoint.
    let (mut rx, follower) = server.watch(&a);
    let mut killed_after = 0;
    while let Some((kind, data)) = rx.recv().await {
        if kind == "checkpoint" && data["step"].as_u64().unwrap_or(0) >= 600 {
            drop(first); // SIGKILL, mid-training

            killed_after = data["step"].as_u64().unwrap();
            break;
        }
    }
    assert!(killed_after >= 600);
    let (_, mid) = server.get_json(&format!("/v1/jobs/{a}")).await;
    assert_eq!(mid["state"], "running", "the dead worker still holds the lease: {mid}");

    let second = spawn_worker(server.dir.path(), &db_url);
    let mut events = Vec::new();
    while let Some(e) = rx.recv().await {
        events.push(e);
    }
    follower.await.unwrap().unwrap();
    let (_, job_a) = server.get_json(&format!("/v1/jobs/{a}")).await;
    assert_eq!(job_a["state"], "succeeded", "{job_a}");
    assert_eq!(job_a["attempts"], 2);
    let at = events
        .iter()
        .position(|(k, _)| k == "resumed")
        .expect("the second attempt resumed");
    let resumed_step = events[at].1["step"].as_u64().unwrap();
    assert!(
        resumed_step >= killed_after,
        "resumed from step {resumed_step}, killed after checkpoint {killed_after}"
    );
    // The second attempt's first progress report continues from the checkpoint's step.
    let next = events[at..]
        .iter()
        .find(|(k, _)| k == "progress")
        .map(|(_, d)| d["step"].as_u64().unwrap())
        .unwrap();
    assert!(
        next > resumed_step && next <= resumed_step + 10,
        "first step after resume: {next}"
    );

    // The same job without interruption, on the surviving worker.
    let (_, b) = server.submit(body).await;
    let b = b["id"].as_str().unwrap().to_string();
    let (_, job_b) = server.follow(&b).await;
    assert_eq!(job_b["state"], "succeeded");
    assert_eq!(job_b["attempts"], 1);
    drop(second);

    let (pa, pb) = (job_a["policy"].as_str().unwrap(), job_b["policy"].as_str().unwrap());
    assert_ne!(pa, pb);
    assert_eq!(
        policy_sha(&server, pa),
        policy_sha(&server, pb),
        "resumed and uninterrupted runs must give identical weights"
    );
    assert_eq!(job_a["result"]["final_loss"], job_b["result"]["final_loss"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_on_postgres_never_run_a_job_twice() {
    let url = postgres_url().await;
    let server = TestServer::start_with(|c| {
        c.storage.database_url = url.clone();
        c.jobs.workers = 0;
    })
    .await;
    let ds = upload_generated(&server, "velocity-runner", 3, 4).await;
    let mut ids = Vec::new();
    for seed in 0..8 {
        let (s, v) = server
            .submit(
                json!({"algorithm": "bc-all", "dataset": ds, "seed": seed, "config": {"preset": "tiny", "steps": 60}}),
            )
            .await;
        assert_eq!(s, 201);
        ids.push(v["id"].as_str().unwrap().to_string());
    }
    let a = spawn_worker(server.dir.path(), &url);
    let b = spawn_worker(server.dir.path(), &url);
    let mut workers = std::collections::BTreeSet::new();
    for id in &ids {
        let (events, job) = server.follow(id).await;
        assert_eq!(job["state"], "succeeded", "{job}");
        assert_eq!(job["attempts"], 1, "{job}");
        let runs: Vec<&serde_json::Value> = events
            .iter()
            .filter(|(k, d)| k == "state" && d["state"] == "running")
            .map(|(_, d)| d)
            .collect();
        assert_eq!(runs.len(), 1, "job {id} ran {} times", runs.len());
        workers.insert(runs[0]["worker"].as_str().unwrap().to_string());
        let (_, cps) = server.get_json(&format!("/v1/jobs/{id}/checkpoints")).await;
        assert_eq!(
            cps["checkpoints"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|c| c["final"] == true)
                .count(),
            1
        );
    }
    drop((a, b));
    assert!(!workers.is_empty());
}

/// Follows a job to its end; a hang fails the test instead of stalling CI.
async fn finished(server: &TestServer, id: &str) -> (Vec<(String, serde_json::Value)>, serde_json::Value) {
    tokio::time::timeout(std::time::Duration::from_secs(300), server.follow(id))
        .await
        .unwrap_or_else(|_| panic!("job {id} did not end within 300 s"))
}

/// What the database holds of a job: its row, every event, checkpoint and metric point.
async fn job_snapshot(server: &TestServer, id: &str) -> String {
    let db = &server.warden().db;
    let job = db.job(id).await.unwrap().expect("job");
    let mut events = Vec::new();
    let mut after = 0;
    loop {
        let page = db.events_after(id, after).await.unwrap();
        let Some(last) = page.last() else { break };
        after = last.id;
        events.extend(page.into_iter().map(|e| (e.id, e.kind, e.data)));
    }
    let checkpoints: Vec<_> = db
        .checkpoints(id)
        .await
        .unwrap()
        .into_iter()
        .map(|c| (c.id, c.step, c.sha256))
        .collect();
    let metrics: Vec<_> = db
        .metrics(id)
        .await
        .unwrap()
        .into_iter()
        .map(|m| (m.name, m.step, m.at_ms))
        .collect();
    format!(
        "{:?} {:?} {:?} {events:?} {checkpoints:?} {metrics:?}",
        job.state, job.attempts, job.result
    )
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .expect("kill")
        .success();
    assert!(ok, "kill {sig}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_paused_past_its_lease_writes_nothing_when_it_resumes() {
    // PostgreSQL, the queue for several worker processes: a process stopped inside a SQLite
    // write transaction would hold the database's one write lock and stall every writer.
    // PostgreSQL ends a session idle in a transaction (10 s), so the takeover can happen.
    let db_url = postgres_url().await;
    let server = TestServer::start_with(|c| {
        c.storage.database_url = db_url.clone();
        c.jobs.workers = 0;
    })
    .await;
    let ds = upload_generated(&server, "hazard-nav", 4, 7).await;
    let body = json!({"algorithm": "bc-all", "dataset": ds, "seed": 13,
                      "config": {"preset": "tiny", "steps": 20000, "checkpoint_every": 500, "report_every": 10}});
    let (_, a) = server.submit(body.clone()).await;
    let a = a["id"].as_str().unwrap().to_string();

    // The first worker logs to a pipe: its "lease lost" line says it has resumed and given up.
    let mut first = worker_command(server.dir.path(), &db_url)
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn warden worker");
    let (log_tx, mut log) = tokio::sync::mpsc::unbounded_channel::<String>();
    let stderr = first.stderr.take().unwrap();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = log_tx.send(line);
        }
    });
    let first = Worker(first);

    // Pause it (SIGSTOP) right after a checkpoint, mid-training.
    let (mut rx, _follower) = server.watch(&a);
    while let Some((kind, data)) = rx.recv().await {
        if kind == "checkpoint" && data["step"].as_u64().unwrap_or(0) >= 1000 {
            signal(&first.0, "-STOP");
            break;
        }
    }
    // A second worker takes the job over once the lease lapses and finishes it.
    let second = spawn_worker(server.dir.path(), &db_url);
    let (_, job_a) = finished(&server, &a).await;
    assert_eq!(job_a["state"], "succeeded", "{job_a}");
    assert_eq!(job_a["attempts"], 2, "{job_a}");
    let before = job_snapshot(&server, &a).await;

    // Resumed, the first worker finds its claim gone: nothing it tries to write may land.
    signal(&first.0, "-CONT");
    let gave_up = tokio::time::timeout(std::time::Duration::from_secs(60), async {
        while let Some(line) = log.recv().await {
            if line.contains("lease lost") {
                return true;
            }
        }
        false
    })
    .await;
    assert_eq!(gave_up, Ok(true), "the resumed worker notices it lost the job");
    assert_eq!(
        job_snapshot(&server, &a).await,
        before,
        "the stale worker's writes landed"
    );

    // And the taken-over run's weights equal an uninterrupted run's.
    drop(first);
    let (_, b) = server.submit(body).await;
    let (_, job_b) = server.follow(b["id"].as_str().unwrap()).await;
    assert_eq!(job_b["state"], "succeeded");
    drop(second);
    assert_eq!(
        policy_sha(&server, job_a["policy"].as_str().unwrap()),
        policy_sha(&server, job_b["policy"].as_str().unwrap()),
        "the taken-over run and an uninterrupted one must give identical weights"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_sigkills_of_the_server_at_seeded_points_still_give_the_uninterrupted_weights() {
    use rand::RngExt;
    const SEED: u64 = 0x0C0FFEE;
    const STEPS: u64 = 20_000;
    let server = TestServer::start_with(|c| c.jobs.workers = 0).await;
    let db_url = server.warden().config.database_url();
    let ds = upload_generated(&server, "hazard-nav", 4, 7).await;
    let config = json!({"preset": "tiny", "steps": STEPS, "checkpoint_every": 400, "report_every": 10});
    let (_, a) = server
        .submit(json!({"algorithm": "bc-all", "dataset": ds, "seed": 17, "max_attempts": 12, "config": config}))
        .await;
    let a = a["id"].as_str().unwrap().to_string();
    let mut g = warden::rng::rng(SEED);
    // In the first half: a kill must land before the attempt can finish (events reach the test
    // ~0.2 s late; the trainer runs several thousand steps a second).
    let mut points: Vec<u64> = (0..10).map(|_| g.random_range(200..STEPS / 2)).collect();
    points.sort_unstable();
    eprintln!("SIGKILL after the first progress report at or past steps {points:?} (seed {SEED:#x})");

    let (mut rx, _follower) = server.watch(&a);
    for (k, point) in points.iter().enumerate() {
        // A whole server (API, worker, trainer process), killed and started again each time.
        let worker = spawn_server(server.dir.path(), &db_url);
        // Count only this attempt's reports: the killed one's may still be in flight.
        let mut claimed = false;
        while let Some((kind, data)) = rx.recv().await {
            if kind == "state" && data["state"] == "running" && data["attempt"] == k as u64 + 1 {
                claimed = true;
            }
            if claimed && kind == "progress" && data["step"].as_u64().unwrap_or(0) >= *point {
                break;
            }
        }
        drop(worker); // SIGKILL, wherever the trainer is
    }
    let last = spawn_server(server.dir.path(), &db_url);
    let (_, job_a) = finished(&server, &a).await;
    assert_eq!(job_a["state"], "succeeded", "{job_a}");
    assert_eq!(
        job_a["attempts"], 11,
        "ten killed attempts and the one that finished: {job_a}"
    );

    let (_, b) = server
        .submit(json!({"algorithm": "bc-all", "dataset": ds, "seed": 17, "config": config}))
        .await;
    let (_, job_b) = server.follow(b["id"].as_str().unwrap()).await;
    assert_eq!(
        (job_b["state"].as_str(), job_b["attempts"].as_i64()),
        (Some("succeeded"), Some(1))
    );
    drop(last);
    assert_eq!(
        policy_sha(&server, job_a["policy"].as_str().unwrap()),
        policy_sha(&server, job_b["policy"].as_str().unwrap()),
        "ten times killed and uninterrupted runs must give identical weights"
    );
}
