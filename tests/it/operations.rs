//! What operators rely on: health checks, gRPC health and reflection, Prometheus metrics,
//! request ids, and shedding with 429 instead of queueing without bound.

use crate::common::*;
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
    // The well-known types the job records use resolve too (a client such as grpcurl asks for
    // each imported file by name).
    let wkt = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::FileByFilename("google/protobuf/struct.proto".into())),
    };
    let mut stream = refl
        .server_reflection_info(futures_util::stream::iter(vec![req, wkt]))
        .await
        .unwrap()
        .into_inner();
    let msg = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected reflection reply")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"warden.v1.DatasetService".to_string()), "{names:?}");
    let msg = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::FileDescriptorResponse(files)) = msg.message_response else {
        panic!("struct.proto is not served: {:?}", msg.message_response)
    };
    assert!(!files.file_descriptor_proto.is_empty());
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

/// Every `warden_…` metric name a PromQL expression refers to.
fn metric_names(expr: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = expr;
    while let Some(i) = rest.find("warden_") {
        let tail = &rest[i..];
        let end = tail
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(tail.len());
        out.push(tail[..end].to_string());
        rest = &tail[end..];
    }
    out
}

/// The metric families `/metrics` exports, by `# TYPE` line: name → type.
fn exported_families(text: &str) -> std::collections::BTreeMap<String, String> {
    text.lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((it.next()?.to_string(), it.next()?.to_string()))
        })
        .collect()
}

/// Whether `name` (a family, or a histogram's `_bucket` / `_sum` / `_count` series) is one
/// that `families` has.
fn is_exported(name: &str, families: &std::collections::BTreeMap<String, String>) -> bool {
    if families.contains_key(name) {
        return true;
    }
    ["_bucket", "_sum", "_count"].iter().any(|suffix| {
        name.strip_suffix(suffix)
            .and_then(|base| families.get(base))
            .is_some_and(|kind| kind == "histogram" || kind == "summary")
    })
}

/// Every PromQL expression of the dashboard: panel targets and query variables.
fn dashboard_exprs(dash: &serde_json::Value) -> Vec<String> {
    let mut out = Vec::new();
    for panel in dash["panels"].as_array().into_iter().flatten() {
        for t in panel["targets"].as_array().into_iter().flatten() {
            out.push(t["expr"].as_str().unwrap_or_default().to_string());
        }
    }
    for var in dash["templating"]["list"].as_array().into_iter().flatten() {
        if let Some(q) = var["query"]["query"].as_str() {
            out.push(q.to_string());
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_and_alerts_query_only_metrics_the_server_exports() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy");
    let dash: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("grafana/warden.json")).unwrap()).unwrap();
    let alerts_text = std::fs::read_to_string(root.join("prometheus/alerts.yml")).unwrap();
    let alerts = yaml_rust2::YamlLoader::load_from_str(&alerts_text).unwrap();
    let mut alert_exprs = Vec::new();
    for group in alerts[0]["groups"].as_vec().unwrap() {
        for rule in group["rules"].as_vec().unwrap() {
            let name = rule["alert"].as_str().unwrap();
            assert!(
                rule["annotations"]["summary"].as_str().is_some(),
                "{name} has no summary"
            );
            alert_exprs.push((name.to_string(), rule["expr"].as_str().unwrap().to_string()));
        }
    }
    let panel_exprs = dashboard_exprs(&dash);
    assert!(panel_exprs.len() >= 10 && alert_exprs.len() >= 5);

    // A short workload that touches every part a panel shows: an upload, an SDQC job, served
    // actions by alias over REST (the branch and V_h metrics) and a refused request.
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "hazard-nav", 3, 2).await;
    let (_, j) = server
        .submit(serde_json::json!({"algorithm": "sdqc", "dataset": ds, "seed": 1,
            "config": {"preset": "tiny", "phase1": {"steps": 20}, "phase2": {"steps": 20}, "phase3": {"steps": 20}}}))
        .await;
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let policy = job["policy"].as_str().unwrap();
    let resp = server
        .http
        .put(server.url("/v1/aliases/ops"))
        .bearer_auth(&server.admin)
        .json(&serde_json::json!({"policy": policy}))
        .send()
        .await
        .unwrap();
    assert!(resp.status().is_success(), "{}", resp.text().await.unwrap());
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(3);
    for seed in 0..3 {
        let resp = server
            .http
            .post(server.url("/v1/policies/ops/act"))
            .bearer_auth(&server.admin)
            .json(&serde_json::json!({"observation": obs, "seed": seed}))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status().as_u16(), 200, "{}", resp.text().await.unwrap());
    }
    let (status, _) = server.get_json("/v1/jobs/job_nope").await;
    assert_eq!(status, 404);

    let families = exported_families(&server.metrics_text().await);
    let mut checked = std::collections::BTreeSet::new();
    let sources = panel_exprs
        .iter()
        .map(|e| ("deploy/grafana/warden.json".to_string(), e.clone()))
        .chain(alert_exprs.iter().map(|(n, e)| (format!("alert {n}"), e.clone())));
    for (source, expr) in sources {
        let names = metric_names(&expr);
        assert!(!names.is_empty(), "{source}: `{expr}` queries no warden metric");
        for name in names {
            assert!(
                is_exported(&name, &families),
                "{source} queries `{name}`, which /metrics does not export after the workload; \
                 exported: {:?}",
                families.keys().collect::<Vec<_>>()
            );
            checked.insert(name);
        }
    }
    // The figures the issue asks an operator to see are on the dashboard.
    for want in [
        "warden_queue_depth",
        "warden_job_attempts_total",
        "warden_job_phase_seconds_bucket",
        "warden_act_compute_seconds_bucket",
        "warden_act_branch_total",
        "warden_act_v_h_low_bucket",
        "warden_dataset_upload_bytes_total",
        "warden_requests_total",
    ] {
        assert!(
            panel_exprs.iter().any(|e| metric_names(e).iter().any(|n| n == want)),
            "the dashboard does not show {want}"
        );
    }
    assert!(checked.len() >= 15, "{checked:?}");
}
