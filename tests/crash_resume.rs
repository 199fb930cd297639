//! A worker process is SIGKILLed mid-training; another worker takes the job over when the
//! lease expires and resumes from the latest checkpoint. With a fixed seed the final weights
//! equal those of an uninterrupted run, bit for bit. Also: two workers sharing one PostgreSQL
//! queue never run the same job twice.

mod common;

use std::process::{Child, Command, Stdio};

use common::*;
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

fn spawn_worker(data: &std::path::Path, db_url: &str) -> Worker {
    let child = Command::new(BIN)
        .args(["worker", "--workers", "1", "--data-dir"])
        .arg(data)
        .env("WARDEN__STORAGE__DATABASE_URL", db_url)
        .env("WARDEN__JOBS__LEASE_MS", "3000")
        .env("WARDEN__JOBS__HEARTBEAT_MS", "300")
        .env("WARDEN__JOBS__POLL_MS", "50")
        .env("WARDEN__JOBS__PROGRESS_INTERVAL_MS", "20")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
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
                      "config": {"preset": "tiny", "steps": 2400, "checkpoint_every": 300, "report_every": 10}});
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
