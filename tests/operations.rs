//! What operators rely on: health checks, gRPC health and reflection, Prometheus metrics,
//! request ids, and shedding with 429 instead of queueing without bound.

mod common;

use common::*;
use warden::dataset::write::Layout;

#[tokio::test]
async fn grpc_health_and_reflection_answer() {
    let server = TestServer::start().await;
    let channel = tonic::transport::Endpoint::from_shared(server.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "warden.v1.DatasetService".into(),
        })
        .await
        .expect("health check")
        .into_inner();
    assert_eq!(
        reply.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut refl = ServerReflectionClient::new(channel);
    let req = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = refl
        .server_reflection_info(futures_util::stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let msg = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected reflection reply")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"warden.v1.DatasetService".to_string()), "{names:?}");
}

#[tokio::test]
async fn metrics_count_requests_per_route_and_responses_carry_request_ids() {
    let server = TestServer::start().await;
    for _ in 0..3 {
        assert_eq!(server.get_json("/v1/datasets").await.0, 200);
    }
    let resp = server
        .http
        .get(server.url("/v1/datasets"))
        .bearer_auth(&server.admin)
        .header("x-request-id", "trace-me-42")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.headers()["x-request-id"], "trace-me-42");
    let resp = server.http.get(server.url("/livez")).send().await.unwrap();
    assert!(!resp.headers()["x-request-id"].is_empty());

    let text = server.metrics_text().await;
    let line = text
        .lines()
        .find(|l| {
            l.starts_with("warden_requests_total")
                && l.contains("method=\"GET\"")
                && l.contains("route=\"/v1/datasets\"")
                && l.contains("status=\"200\"")
        })
        .unwrap_or_else(|| panic!("no request counter in:\n{text}"));
    let count: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
    assert!(count >= 4.0, "{line}");
    assert!(
        text.contains("warden_request_duration_seconds_bucket"),
        "latency histogram missing"
    );
}

#[tokio::test]
async fn uploads_beyond_the_limit_are_shed_with_429() {
    let server = TestServer::start_with(|c| c.datasets.max_concurrent_uploads = 1).await;
    let bytes = mcap_bytes(
        &transitions(2, 5, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    // Hold the first upload open: its body arrives through a channel we control.
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, std::io::Error>>(4);
    tx.send(Ok(bytes[..16].to_vec())).await.unwrap();
    let body = reqwest::Body::wrap_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    let first = server
        .http
        .post(server.url("/v1/datasets?name=slow"))
        .bearer_auth(&server.admin)
        .body(body)
        .send();
    let first = tokio::spawn(first);
    while server.warden().uploads_in_progress() == 0 {
        tokio::task::yield_now().await;
    }
    let (status, v) = server.upload("second", bytes.clone(), Some(&server.admin)).await;
    assert_eq!(status, 429, "{v}");
    assert_eq!(v["error"]["code"], "resource_exhausted");
    tx.send(Ok(bytes[16..].to_vec())).await.unwrap();
    drop(tx);
    let resp = first.await.unwrap().unwrap();
    assert_eq!(resp.status().as_u16(), 201);
    assert_eq!(server.warden().uploads_in_progress(), 0);
}

#[tokio::test]
async fn interrupted_upload_leaves_nothing() {
    let server = TestServer::start().await;
    let bytes = mcap_bytes(
        &transitions(2, 5, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, std::io::Error>>(4);
    tx.send(Ok(bytes[..bytes.len() / 2].to_vec())).await.unwrap();
    let body = reqwest::Body::wrap_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    let req = tokio::spawn(
        server
            .http
            .post(server.url("/v1/datasets?name=cut"))
            .bearer_auth(&server.admin)
            .body(body)
            .send(),
    );
    while server.warden().uploads_in_progress() == 0 {
        tokio::task::yield_now().await;
    }
    // The client dies mid-body.
    tx.send(Err(std::io::Error::other("client crashed"))).await.unwrap();
    let _ = req.await.unwrap();
    while server.warden().uploads_in_progress() > 0 {
        tokio::task::yield_now().await;
    }
    assert_eq!(server.stored_entries(), (0, 0));
    assert_eq!(
        server.get_json("/v1/datasets").await.1["datasets"]
            .as_array()
            .map(Vec::len),
        Some(0)
    );
}

/// The value of the first sample of `name` whose labels contain every one of `labels`.
fn sample(text: &str, name: &str, labels: &[&str]) -> Option<f64> {
    text.lines()
        .filter(|l| l.starts_with(name) && !l.starts_with('#'))
        .filter(|l| l[name.len()..].starts_with(['{', ' ']))
        .find(|l| labels.iter().all(|want| l.contains(want)))
        .and_then(|l| l.rsplit(' ').next()?.parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operator_metrics_are_exported_after_a_short_workload() {
    let server = TestServer::start().await;
    let before = server.metrics_text().await;
    // Alerting counters are there before their first event.
    for name in [
        "warden_leases_lost_total",
        "warden_dataset_upload_bytes_total",
        "warden_worker_busy",
    ] {
        assert!(
            sample(&before, name, &[]).is_some(),
            "{name} missing at start:\n{before}"
        );
    }
    let uploaded_before = sample(&before, "warden_dataset_upload_bytes_total", &[]).unwrap();
    let bytes = mcap_bytes(
        &transitions(4, 30, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let size = bytes.len() as f64;
    let (status, v) = server.upload("ops", bytes, Some(&server.admin)).await;
    assert_eq!(status, 201, "{v}");
    let (status, job) = server
        .submit(serde_json::json!({"algorithm": "bc-all", "dataset": v["id"], "config": {"preset": "tiny"}}))
        .await;
    assert_eq!(status, 201, "{job}");
    let (_, done) = server.follow(job["id"].as_str().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");

    let after = server.metrics_text().await;
    let uploaded = sample(&after, "warden_dataset_upload_bytes_total", &[]).unwrap();
    assert!(
        uploaded - uploaded_before >= size,
        "{uploaded_before} → {uploaded}, file {size}"
    );
    let phases = sample(
        &after,
        "warden_job_phase_seconds_count",
        &["algorithm=\"bc-all\"", "phase=\"train\""],
    );
    assert!(phases.is_some_and(|n| n >= 1.0), "no phase duration:\n{after}");
    // Tiny BC checkpoints every 100 of its 300 steps.
    let writes = sample(&after, "warden_checkpoint_write_seconds_count", &[]);
    assert!(writes.is_some_and(|n| n >= 3.0), "{writes:?}");
}
