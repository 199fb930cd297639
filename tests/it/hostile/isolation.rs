//! Jobs cannot take the server down: a job whose estimate is above the limit is refused at
//! submission, and a trainer that allocates past its process limit dies alone — its job fails
//! with the reason after `jobs.max_crashes` deaths, the API answers throughout, and the job
//! queued behind it trains (in a trainer process too) and succeeds; a cancel reaches a trainer
//! process.

use std::time::Duration;

use serde_json::json;
use warden::dataset::write::Layout;

use crate::common::*;

const MIB: u64 = 1 << 20;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trainer_that_outgrows_its_limit_dies_alone() {
    let server = TestServer::start_with(|c| {
        c.jobs.isolation = warden::config::Isolation::Process;
        c.jobs.max_job_memory_bytes = 512 * MIB;
        c.jobs.max_crashes = 2;
        c.jobs.workers = 1;
    })
    .await;
    let bytes = mcap_bytes(
        &transitions(8, 20, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let (status, v) = server.upload("small", bytes, Some(&server.admin)).await;
    assert_eq!(status, 201, "{v}");
    let dataset = v["id"].as_str().unwrap().to_string();

    // Refused at submission: 16 layers of 8,192 units with Adam state are ~17 GB.
    let (status, v) = server
        .submit(json!({"algorithm": "bc-all", "dataset": dataset,
            "config": {"preset": "tiny", "hidden": 8192, "layers": 16}}))
        .await;
    assert_eq!(status, 400, "{v}");
    let msg = v["error"]["message"].as_str().unwrap_or_default().to_string();
    assert!(
        msg.contains("jobs.max_job_memory_bytes") && msg.contains("policy network"),
        "{msg}"
    );

    // 3 GiB is past the trainer's address-space limit (512 MiB + 2 GiB headroom).
    let (status, hog) = server
        .submit(json!({"algorithm": "bc-all", "dataset": dataset, "max_attempts": 5,
            "config": {"preset": "tiny", "fail_alloc_bytes": 3u64 << 30}}))
        .await;
    assert_eq!(status, 201, "{hog}");
    let (status, next) = server
        .submit(json!({"algorithm": "bc-all", "dataset": dataset, "config": {"preset": "tiny"}}))
        .await;
    assert_eq!(status, 201, "{next}");
    let hog_id = hog["id"].as_str().unwrap().to_string();

    // The API answers while the trainer dies (twice) and the job fails.
    let (mut events, watcher) = server.watch(&hog_id);
    let mut probes = 0;
    loop {
        let (status, _) = server.get_json("/livez").await;
        assert_eq!(status, 200, "the API stopped answering");
        probes += 1;
        match tokio::time::timeout(Duration::from_millis(200), events.recv()).await {
            Ok(Some((kind, d))) if kind == "state" && d["state"] == "failed" => break,
            Ok(Some((kind, d))) if kind == "state" && d["state"] == "succeeded" => panic!("{d}"),
            Ok(None) => break,
            _ => {}
        }
    }
    watcher.abort();
    let (_, job) = server.get_json(&format!("/v1/jobs/{hog_id}")).await;
    assert_eq!(job["state"], "failed", "{job}");
    let error = job["error"].as_str().unwrap_or_default();
    assert!(error.contains("signal 6"), "{error}");
    assert!(
        error.contains("memory allocation"),
        "the trainer's last log line is quoted: {error}"
    );
    assert!(error.contains("jobs.max_crashes is 2"), "{error}");
    assert_eq!(
        job["attempts"], 2,
        "failed at the second death, not after all 5 attempts: {job}"
    );
    assert!(probes >= 2, "{probes}");

    // The job behind it trains in a trainer process too, and within its estimate.
    let (_, done) = server.follow(next["id"].as_str().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let peak = done["result"]["trainer_peak_rss_bytes"]
        .as_u64()
        .expect("peak RSS reported");
    let estimate = done["result"]["memory_estimate_bytes"]
        .as_u64()
        .expect("estimate reported");
    assert!(peak > 8 * MIB, "a trainer process of {peak} bytes did not load burn");
    assert!(peak <= estimate, "used {peak} bytes, estimated {estimate}");

    // A cancel reaches a trainer process through its pipe; it stops within a step or so.
    let (status, long) = server
        .submit(json!({"algorithm": "bc-all", "dataset": dataset,
            "config": {"preset": "tiny", "steps": 10_000_000, "report_every": 10}}))
        .await;
    assert_eq!(status, 201, "{long}");
    let long_id = long["id"].as_str().unwrap().to_string();
    let (mut events, watcher) = server.watch(&long_id);
    while let Some((kind, _)) = events.recv().await {
        if kind == "progress" {
            break;
        }
    }
    watcher.abort();
    let resp = server
        .http
        .post(server.url(&format!("/v1/jobs/{long_id}/cancel")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert!(resp.status().is_success(), "{}", resp.status());
    let (_, ended) = server.follow(&long_id).await;
    assert_eq!(ended["state"], "cancelled", "{ended}");
    assert_eq!(ended["attempts"], 1, "{ended}");
    let (status, _) = server.get_json("/livez").await;
    assert_eq!(status, 200);
}
