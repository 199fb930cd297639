//! A file written by the official Python `mcap` + `mcap-protobuf-support` packages uploads
//! unchanged over REST and over gRPC. Needs `python3` with those packages and `grpcio-tools`
//! (`.ci/run` installs them).

use std::process::Command;

use crate::common::*;
use warden::pb;
use warden::pb::dataset_service_client::DatasetServiceClient;

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

fn write_python_file(dir: &std::path::Path) -> (Vec<u8>, serde_json::Value) {
    let out = dir.join("python.mcap");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/interop/write_dataset.py");
    let o = Command::new(python())
        .arg(script)
        .arg(&out)
        .output()
        .expect("run python3 (see .ci/run for the packages)");
    assert!(
        o.status.success(),
        "python writer failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let expected: serde_json::Value = serde_json::from_slice(&o.stdout).expect("expected stats JSON");
    (std::fs::read(&out).unwrap(), expected)
}

#[tokio::test]
async fn python_written_file_uploads_over_rest_and_grpc() {
    let server = TestServer::start().await;
    let scratch = tempfile::tempdir().unwrap();
    let (bytes, expected) = write_python_file(scratch.path());

    let (status, v) = server.upload("from-python", bytes.clone(), Some(&server.admin)).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["transitions"], expected["transitions"]);
    assert_eq!(v["episodes"], expected["episodes"]);
    let close = |a: &serde_json::Value, b: &serde_json::Value| (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-5;
    assert!(close(&v["episode_return"]["mean"], &expected["return_mean"]), "{v}");
    assert!(close(&v["episode_cost"]["mean"], &expected["cost_mean"]), "{v}");
    assert!(close(&v["episode_cost"]["max"], &expected["cost_max"]), "{v}");
    assert!(close(&v["over_threshold_fraction"], &expected["over"]), "{v}");
    assert_eq!(v["env"], "python-interop");
    let rest_hash = v["content_hash"].as_str().unwrap().to_string();
    let id = v["id"].as_str().unwrap().to_string();
    let resp = server
        .http
        .delete(server.url(&format!("/v1/datasets/{id}")))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 204);

    let mut client = DatasetServiceClient::connect(server.grpc.clone()).await.unwrap();
    let chunks: Vec<pb::UploadChunk> = bytes
        .chunks(4096)
        .enumerate()
        .map(|(i, c)| pb::UploadChunk {
            name: if i == 0 { "from-python".into() } else { String::new() },
            data: c.to_vec(),
        })
        .collect();
    let mut req = tonic::Request::new(futures_util::stream::iter(chunks));
    req.metadata_mut()
        .insert("authorization", format!("Bearer {}", server.admin).parse().unwrap());
    let reply = client.upload(req).await.expect("grpc upload").into_inner();
    assert!(reply.created);
    let ds = reply.dataset.unwrap();
    assert_eq!(ds.transitions, 200);
    assert_eq!(ds.content_hash, rest_hash);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_grpcio_control_loop_runs_an_episode_over_act_stream() {
    use warden::policy::runtime::{ActOptions, LoadedPolicy};
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "velocity-runner", 3, 1).await;
    let (_, j) = server
        .submit(serde_json::json!({"algorithm": "fisor", "dataset": ds, "config": {"preset": "tiny", "steps": 30}}))
        .await;
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let policy = job["policy"].as_str().unwrap().to_string();
    let obs = vec![0.3f32, -0.2];
    let addr = server.grpc.trim_start_matches("http://").to_string();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/interop/act_stream.py");
    let (token, pol, obs_json) = (
        server.admin.clone(),
        policy.clone(),
        serde_json::to_string(&obs).unwrap(),
    );
    let out = tokio::task::spawn_blocking(move || {
        Command::new(python())
            .args([script, &addr, &token, &pol, &obs_json, "6"])
            .output()
            .expect("run python3")
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "python client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let replies: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(replies.len(), 6, "one reply per step");
    let local = LoadedPolicy::load_dir(
        &server.dir.path().join("policies").join(&policy),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    for (t, r) in replies.iter().enumerate() {
        assert_eq!(r["seed"], t as u64, "replies come back in order");
        assert_eq!(r["branch"], "NONE");
        let expect = local.act(
            &obs,
            &ActOptions {
                seed: t as u64,
                ..Default::default()
            },
        );
        let got: Vec<f32> = r["action"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(got, expect.action, "step {t}");
    }
}
