//! A file written by the official Python `mcap` + `mcap-protobuf-support` packages uploads
//! unchanged over REST and over gRPC. Needs `python3` with those packages and `grpcio-tools`
//! (`.ci/run` installs them).

mod common;

use std::process::Command;

use common::*;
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
