//! Training jobs end to end: submit over REST, run on worker tasks, succeed with a policy
//! artifact; validation, idempotency, cancel, retry, checkpoints — on SQLite and PostgreSQL.

use crate::common::*;
use serde_json::json;

async fn submit_ok(server: &TestServer, body: serde_json::Value) -> String {
    let (status, v) = server.submit(body).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["state"], "queued");
    v["id"].as_str().unwrap().to_string()
}

async fn run_to_success(server: &TestServer) {
    let ds = upload_generated(server, "hazard-nav", 6, 1).await;
    let id = submit_ok(
        server,
        json!({"algorithm": "bc-safe", "dataset": ds, "config": {"preset": "tiny", "steps": 200, "checkpoint_every": 50}, "seed": 3}),
    )
    .await;
    let (events, job) = server.follow(&id).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 1);
    assert_eq!(job["progress"]["step"], 200);
    assert_eq!(job["progress"]["total"], 200);
    assert!(job["result"]["final_loss"].as_f64().unwrap().is_finite());
    assert!(job["result"]["episodes_used"].as_u64().unwrap() < 6 || job["result"]["episodes_used"] == 6);
    assert_eq!(job["config"]["hidden"], 32, "defaults of the tiny preset are echoed");
    let states: Vec<&str> = events
        .iter()
        .filter(|(k, _)| k == "state")
        .filter_map(|(_, d)| d["state"].as_str())
        .collect();
    assert_eq!(states, vec!["queued", "running", "succeeded"]);
    assert!(events.iter().any(|(k, _)| k == "progress"));

    // Checkpoints: retention keeps the newest three plus the final one.
    let (_, cps) = server.get_json(&format!("/v1/jobs/{id}/checkpoints")).await;
    let cps = cps["checkpoints"].as_array().unwrap().clone();
    assert!(cps.iter().any(|c| c["final"] == true && c["step"] == 200));
    assert!(cps.len() <= 4, "{cps:?}");
    // The metric series is stored.
    let (_, m) = server.get_json(&format!("/v1/jobs/{id}/metrics")).await;
    let loss = m["metrics"]["loss"].as_array().unwrap();
    assert!(!loss.is_empty());
    assert_eq!(loss.last().unwrap()["step"], 200);

    // The policy artifact is registered and self-describing.
    let policy = job["policy"].as_str().unwrap();
    assert!(policy.starts_with("pol_"));
    let (status, manifest) = server.get_json(&format!("/v1/policies/{policy}")).await;
    assert_eq!(status, 200);
    assert_eq!(manifest["algorithm"], "bc-safe");
    assert_eq!(manifest["seed"], 3);
    assert_eq!(manifest["compute_backend"], "flex");
    let (m, files) = warden::policy::artifact::read_dir(&server.dir.path().join("policies").join(policy))
        .expect("artifact verifies");
    assert_eq!(m.files.len(), 1);
    assert!(!files[0].1.is_empty());
    let (_, list) = server.get_json("/v1/policies").await;
    assert_eq!(list["policies"].as_array().unwrap().len(), 1);

    // The dataset can be deleted once no job is queued or running.
    let resp = server
        .http
        .delete(server.url(&format!("/v1/datasets/{ds}")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 204);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_run_succeed_over_rest_on_sqlite() {
    let server = TestServer::start().await;
    run_to_success(&server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_run_succeed_over_rest_on_postgres() {
    let url = postgres_url().await;
    let server = TestServer::start_with(|c| c.storage.database_url = url).await;
    assert_eq!(server.warden().db.backend(), warden::store::Backend::Postgres);
    run_to_success(&server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_submissions_name_the_problem() {
    let server = TestServer::start_with(|c| c.jobs.workers = 0).await;
    let ds = upload_generated(&server, "velocity-runner", 2, 1).await;
    let cases = [
        (
            json!({"algorithm": "bc-all", "dataset": ds, "config": {"stepz": 5}}),
            400,
            "stepz",
        ),
        (
            json!({"algorithm": "bc-all", "dataset": ds, "config": {"steps": 0}}),
            400,
            "steps",
        ),
        (
            json!({"algorithm": "bc-all", "dataset": ds, "config": {"lr": "fast"}}),
            400,
            "lr",
        ),
        (
            json!({"algorithm": "bc-all", "dataset": ds, "config": {"preset": "huge"}}),
            400,
            "preset",
        ),
        (json!({"algorithm": "sarsa", "dataset": ds}), 400, "sarsa"),
        (json!({"algorithm": "bc-all"}), 400, "dataset"),
        (json!({"algorithm": "bc-all", "dataset": "ds_nope"}), 404, "ds_nope"),
        (
            json!({"algorithm": "bc-all", "dataset": ds, "max_attempts": 0}),
            400,
            "max_attempts",
        ),
        (
            json!({"algorithm": "bc-all", "dataset": ds, "colour": "red"}),
            400,
            "colour",
        ),
    ];
    for (body, status, needle) in cases {
        let (got, v) = server.submit(body.clone()).await;
        assert_eq!(got, status, "{body}: {v}");
        let msg = v["error"]["message"].as_str().unwrap_or_default();
        assert!(msg.contains(needle), "{body}: {msg}");
    }
    let (_, list) = server.get_json("/v1/jobs").await;
    assert_eq!(list["jobs"].as_array().unwrap().len(), 0, "nothing was queued");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotent_resubmission_and_queued_cancel() {
    let server = TestServer::start_with(|c| c.jobs.workers = 0).await;
    let ds = upload_generated(&server, "velocity-runner", 2, 1).await;
    let body =
        json!({"algorithm": "bc-all", "dataset": ds, "config": {"preset": "tiny"}, "idempotency_key": "nightly-42"});
    let (s1, a) = server.submit(body.clone()).await;
    let (s2, b) = server.submit(body.clone()).await;
    assert_eq!((s1, s2), (201, 200));
    assert_eq!(a["id"], b["id"]);
    let mut other = body.clone();
    other["seed"] = json!(9);
    let (s3, c) = server.submit(other).await;
    assert_eq!(s3, 409, "{c}");

    // With no workers the job stays queued; cancelling it is immediate.
    let id = a["id"].as_str().unwrap();
    let resp = server
        .http
        .post(server.url(&format!("/v1/jobs/{id}/cancel")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    let v: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(v["state"], "cancelled");
    let resp = server
        .http
        .post(server.url(&format!("/v1/jobs/{id}/cancel")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 409, "a finished job cannot be cancelled again");
    let (_, list) = server.get_json("/v1/jobs?state=cancelled").await;
    assert_eq!(list["jobs"].as_array().unwrap().len(), 1);
    let (_, list) = server.get_json("/v1/jobs?state=queued").await;
    assert_eq!(list["jobs"].as_array().unwrap().len(), 0);
    let (s, _) = server.get_json("/v1/jobs?state=bogus").await;
    assert_eq!(s, 400);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn running_job_cancels_within_a_step_and_dataset_in_use_is_protected() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "velocity-runner", 3, 1).await;
    let id = submit_ok(
        &server,
        json!({"algorithm": "bc-all", "dataset": ds, "config": {"preset": "tiny", "steps": 10_000_000}}),
    )
    .await;
    // Wait for the first progress event, then cancel.
    let (mut rx, follower) = server.watch(&id);
    while let Some((kind, _)) = rx.recv().await {
        if kind == "progress" {
            break;
        }
    }
    let resp = server
        .http
        .delete(server.url(&format!("/v1/datasets/{ds}")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 409, "a running job's dataset cannot be deleted");
    let resp = server
        .http
        .post(server.url(&format!("/v1/jobs/{id}/cancel")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    follower.await.unwrap().unwrap();
    let (_, job) = server.get_json(&format!("/v1/jobs/{id}")).await;
    assert_eq!(job["state"], "cancelled", "{job}");
    assert!(job["policy"].is_null());
    assert!(job["progress"]["step"].as_u64().unwrap() < 10_000_000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn injected_failure_is_retried_and_resumes_from_its_checkpoint() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "circle", 3, 2).await;
    let id = submit_ok(
        &server,
        json!({"algorithm": "bc-all", "dataset": ds, "max_attempts": 3,
               "config": {"preset": "tiny", "steps": 200, "checkpoint_every": 50, "fail_at_step": 120, "fail_attempts": 1}}),
    )
    .await;
    let (events, job) = server.follow(&id).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2);
    let retry = events
        .iter()
        .find(|(k, d)| k == "state" && d["state"] == "queued" && d.get("error").is_some());
    assert!(
        retry.is_some_and(|(_, d)| d["error"].as_str().unwrap().contains("injected failure at step 120")),
        "{events:?}"
    );
    let resumed = events.iter().find(|(k, _)| k == "resumed").expect("resumed event");
    assert_eq!(
        resumed.1["step"], 100,
        "the second attempt resumes from the newest checkpoint"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failures_exhaust_attempts_and_data_errors_fail_at_once() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "circle", 3, 2).await;
    let id = submit_ok(
        &server,
        json!({"algorithm": "bc-all", "dataset": ds, "max_attempts": 2,
               "config": {"preset": "tiny", "steps": 100, "fail_at_step": 10, "fail_attempts": 5}}),
    )
    .await;
    let (_, job) = server.follow(&id).await;
    assert_eq!(job["state"], "failed");
    assert_eq!(job["attempts"], 2);
    assert!(job["error"].as_str().unwrap().contains("injected failure"));

    // bc-safe on data without a cost threshold: a config error, failed at once, not retried.
    let mut d = declared(box_space(3), box_space(2));
    d.cost_threshold = None;
    let bytes = mcap_bytes(&transitions(3, 10, 3, 2), &d, warden::dataset::write::Layout::default());
    let (_, v) = server.upload("no-threshold", bytes, Some(&server.admin)).await;
    let ds2 = v["id"].as_str().unwrap().to_string();
    let id = submit_ok(
        &server,
        json!({"algorithm": "bc-safe", "dataset": ds2, "max_attempts": 3, "config": {"preset": "tiny"}}),
    )
    .await;
    let (_, job) = server.follow(&id).await;
    assert_eq!(job["state"], "failed", "{job}");
    assert_eq!(job["attempts"], 1, "{job}");
    assert!(job["error"].as_str().unwrap().contains("cost threshold"), "{job}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_job_service_submits_and_watches_to_the_end() {
    use warden::pb;
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "gridworld", 4, 3).await;
    let mut client = pb::job_service_client::JobServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {}", server.admin).parse().unwrap();
    let mut req = tonic::Request::new(pb::SubmitJobRequest {
        algorithm: "bc-all".into(),
        dataset: Some(ds),
        config_json: r#"{"preset":"tiny","steps":120}"#.into(),
        seed: 1,
        priority: 0,
        max_attempts: None,
        idempotency_key: None,
    });
    req.metadata_mut().insert("authorization", auth.clone());
    let job = client.submit(req).await.unwrap().into_inner();
    assert!(job.created);
    assert_eq!(job.state, "queued");
    assert_eq!(job.job_state(), pb::JobState::Queued);
    assert_eq!(job.seed, 1);
    // The config as a Struct, defaults filled in, the same as config_json.
    let config = job.config.as_ref().expect("a typed config");
    assert_eq!(
        config.fields["steps"].kind,
        Some(prost_types::value::Kind::NumberValue(120.0))
    );
    assert_eq!(
        config.fields.len(),
        serde_json::from_str::<serde_json::Value>(&job.config_json)
            .unwrap()
            .as_object()
            .unwrap()
            .len()
    );
    let mut req = tonic::Request::new(pb::WatchJobRequest {
        id: job.id.clone(),
        after_event: 0,
    });
    req.metadata_mut().insert("authorization", auth.clone());
    let mut stream = client.watch_job(req).await.unwrap().into_inner();
    let mut kinds = Vec::new();
    let mut end = None;
    let mut typed_end = None;
    let mut progress_data = 0;
    while let Some(ev) = stream.message().await.unwrap() {
        if ev.kind == "end" {
            end = Some(ev.data_json.clone());
            typed_end = ev.job.clone();
        } else if ev.kind == "progress" && ev.data.is_some() {
            progress_data += 1;
        }
        kinds.push(ev.kind);
    }
    let end: serde_json::Value = serde_json::from_str(&end.expect("an end message")).unwrap();
    assert_eq!(end["state"], "succeeded");
    assert!(progress_data > 0, "progress events carry their data typed");
    let typed_end = typed_end.expect("the end event's typed record");
    assert_eq!(typed_end.job_state(), pb::JobState::Succeeded);
    let progress = typed_end.progress.as_ref().expect("typed progress");
    assert_eq!(progress.step, end["progress"]["step"].as_u64().unwrap());
    assert_eq!(progress.step, progress.total);
    let loss = &typed_end.result.as_ref().expect("a typed result").fields["final_loss"];
    assert_eq!(
        loss.kind,
        Some(prost_types::value::Kind::NumberValue(
            end["result"]["final_loss"].as_f64().unwrap()
        ))
    );
    assert!(typed_end.finished_at.is_some() && typed_end.policy.is_some());
    assert!(kinds.contains(&"progress".to_string()) && kinds.contains(&"checkpoint".to_string()));
    // Discrete gridworld actions: BC trains a classifier, so the loss is a cross-entropy.
    assert!(end["result"]["final_loss"].as_f64().unwrap() > 0.0);
    let mut req = tonic::Request::new(pb::ListJobsRequest {
        state: "succeeded".into(),
        algorithm: String::new(),
        limit: 0,
        cursor: String::new(),
        job_state: 0,
    });
    req.metadata_mut().insert("authorization", auth.clone());
    assert_eq!(client.list(req).await.unwrap().into_inner().jobs.len(), 1);
    // The enum filter takes precedence over the string one.
    for (code, n) in [(pb::JobState::Succeeded, 1), (pb::JobState::Failed, 0)] {
        let mut req = tonic::Request::new(pb::ListJobsRequest {
            state: "queued".into(),
            job_state: code.into(),
            ..Default::default()
        });
        req.metadata_mut().insert("authorization", auth.clone());
        assert_eq!(client.list(req).await.unwrap().into_inner().jobs.len(), n, "{code:?}");
    }
    // Write scope is needed to submit.
    let read = server
        .warden()
        .create_token("r", warden::auth::Scopes(vec![warden::auth::Scope::Read]))
        .await
        .unwrap()
        .secret;
    let mut req = tonic::Request::new(pb::SubmitJobRequest {
        algorithm: "bc-all".into(),
        ..Default::default()
    });
    req.metadata_mut()
        .insert("authorization", format!("Bearer {read}").parse().unwrap());
    assert_eq!(
        client.submit(req).await.unwrap_err().code(),
        tonic::Code::PermissionDenied
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_checkpoints_and_releases_and_a_corrupt_checkpoint_falls_back() {
    let mut server = TestServer::start().await;
    let ds = upload_generated(&server, "velocity-runner", 3, 5).await;
    let id = submit_ok(
        &server,
        json!({"algorithm": "bc-all", "dataset": ds, "config": {"preset": "tiny", "steps": 10_000_000, "checkpoint_every": 40}}),
    )
    .await;
    // Wait for two periodic checkpoints.
    let (mut rx, follower) = server.watch(&id);
    let mut seen = 0;
    while let Some((k, _)) = rx.recv().await {
        if k == "checkpoint" {
            seen += 1;
            if seen == 2 {
                break;
            }
        }
    }
    // Graceful worker shutdown: checkpoint, release the lease, back to the queue.
    server.stop_workers.cancel();
    for w in server.workers.drain(..) {
        w.await.unwrap();
    }
    let (_, job) = server.get_json(&format!("/v1/jobs/{id}")).await;
    assert_eq!(job["state"], "queued", "{job}");
    assert_eq!(job["attempts"], 0, "a released job does not spend an attempt");
    assert!(job["worker"].is_null());
    let cps = server.warden().db.checkpoints(&id).await.unwrap();
    assert!(cps.len() >= 2);
    let newest = &cps[0];
    assert!(
        newest.step >= 80,
        "the shutdown checkpoint is the newest: step {}",
        newest.step
    );
    // Corrupt the newest checkpoint on disk: the next attempt must fall back to the previous.
    let mut bytes = std::fs::read(&newest.path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&newest.path, bytes).unwrap();
    let previous_step = cps[1].step;

    let stop = tokio_util::sync::CancellationToken::new();
    let workers = warden::jobs::spawn_workers(server.warden().clone(), 1, stop.clone());
    let mut corrupt_seen = false;
    let mut resumed_at = None;
    while let Some((k, d)) = rx.recv().await {
        if k == "checkpoint_corrupt" {
            corrupt_seen = true;
            assert_eq!(d["step"].as_i64(), Some(newest.step));
        }
        if k == "resumed" {
            resumed_at = d["step"].as_i64();
            break;
        }
    }
    assert!(corrupt_seen, "the corrupt checkpoint is reported");
    assert_eq!(
        resumed_at,
        Some(previous_step),
        "resumed from the previous intact checkpoint"
    );
    let resp = server
        .http
        .post(server.url(&format!("/v1/jobs/{id}/cancel")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    while rx.recv().await.is_some() {}
    follower.await.unwrap().unwrap();
    let (_, job) = server.get_json(&format!("/v1/jobs/{id}")).await;
    assert_eq!(job["state"], "cancelled");
    stop.cancel();
    for w in workers {
        w.await.unwrap();
    }
}

/// Leases are measured by the database's clock: a claim's lease ends `lease_ms` after the
/// database's now, whatever the worker host's clock says (on SQLite and on PostgreSQL).
async fn lease_follows_the_database_clock(server: &TestServer) {
    let ds = upload_generated(server, "hazard-nav", 2, 3).await;
    submit_ok(
        server,
        json!({"algorithm": "bc-all", "dataset": ds, "config": {"preset": "tiny", "steps": 10}}),
    )
    .await;
    let db = &server.warden().db;
    let before = db.clock_ms().await.unwrap();
    let job = db
        .claim_job("clock-test", 60_000, &warden::store::now_rfc3339())
        .await
        .unwrap()
        .expect("the queued job is claimed");
    let after = db.clock_ms().await.unwrap();
    let expires = job.lease_expires_ms.expect("a running job has a lease");
    assert!(
        (before + 60_000..=after + 60_000).contains(&expires),
        "lease ends at {expires}, database clock {before}..{after} + 60 s"
    );
    let host = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64;
    // Same machine here, so the clocks agree; the lease was not computed from the host's.
    assert!((host - after).abs() < 5_000, "database clock {after}, host {host}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leases_follow_the_database_clock_on_sqlite_and_postgres() {
    let server = TestServer::start_with(|c| c.jobs.workers = 0).await;
    lease_follows_the_database_clock(&server).await;
    let url = postgres_url().await;
    let pg = TestServer::start_with(|c| {
        c.storage.database_url = url.clone();
        c.jobs.workers = 0;
    })
    .await;
    lease_follows_the_database_clock(&pg).await;
}
