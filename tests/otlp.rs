//! Traces as an operator's collector receives them: an OTLP trace receiver in this process
//! (the collector protocol's own tonic service, and its HTTP/protobuf form), Warden's spans
//! exported to it, the caller's `traceparent` honoured, and export that never blocks.
//! Its own test binary: the first test installs the process-wide tracing subscriber.

mod common;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::{TraceService, TraceServiceServer};
use opentelemetry_proto::tonic::collector::trace::v1::{ExportTraceServiceRequest, ExportTraceServiceResponse};
use opentelemetry_proto::tonic::common::v1::any_value::Value as AnyValue;
use opentelemetry_proto::tonic::trace::v1::Span;
use serde_json::json;
use warden::config::{OtlpProtocol, TelemetryConfig};
use warden::pb;

/// Every span the receiver got, with its resource's `service.name`.
#[derive(Clone, Default)]
struct Received(Arc<Mutex<Vec<(String, Span)>>>);

impl Received {
    fn take(&self, req: ExportTraceServiceRequest) {
        let mut all = self.0.lock().unwrap();
        for rs in req.resource_spans {
            let service = rs
                .resource
                .iter()
                .flat_map(|r| &r.attributes)
                .find(|kv| kv.key == "service.name")
                .and_then(|kv| string_value(kv.value.as_ref()?.value.as_ref()?))
                .unwrap_or_default();
            for ss in rs.scope_spans {
                for s in ss.spans {
                    all.push((service.clone(), s));
                }
            }
        }
    }

    fn spans(&self) -> Vec<Span> {
        self.0.lock().unwrap().iter().map(|(_, s)| s.clone()).collect()
    }

    /// Waits (polling, bounded) until `done` holds for the spans received.
    async fn until(&self, what: &str, done: impl Fn(&[Span]) -> bool) -> Vec<Span> {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let spans = self.spans();
            if done(&spans) {
                return spans;
            }
            assert!(
                Instant::now() < deadline,
                "{what}: not received within 30 s; got {:?}",
                spans.iter().map(|s| &s.name).collect::<Vec<_>>()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

/// Each trace as an indented tree of span names with a few attributes, roots in start order.
fn tree(spans: &[Span]) -> String {
    let mut out = String::new();
    let mut roots: Vec<&Span> = spans
        .iter()
        .filter(|s| s.parent_span_id.is_empty() || !spans.iter().any(|p| p.span_id == s.parent_span_id))
        .collect();
    roots.sort_by_key(|s| s.start_time_unix_nano);
    fn walk(s: &Span, all: &[Span], depth: usize, out: &mut String) {
        let keys = [
            "job_id",
            "phase",
            "transitions",
            "http.response.status_code",
            "branch",
            "rpc.grpc.status_code",
            "steps",
        ];
        let shown: Vec<String> = keys
            .iter()
            .filter_map(|k| attr(s, k).map(|v| format!("{k}={v}")))
            .collect();
        let ms = s.end_time_unix_nano.saturating_sub(s.start_time_unix_nano) as f64 / 1e6;
        let links = if s.links.is_empty() {
            ""
        } else {
            "  (linked to the submitting request)"
        };
        out.push_str(&format!(
            "{}{} [{ms:.1} ms] {}{links}\n",
            "  ".repeat(depth),
            s.name,
            shown.join(" ")
        ));
        let mut children: Vec<&Span> = all.iter().filter(|c| c.parent_span_id == s.span_id).collect();
        children.sort_by_key(|c| c.start_time_unix_nano);
        for c in children {
            walk(c, all, depth + 1, out);
        }
    }
    for r in roots {
        let trace: String = r.trace_id.iter().map(|x| format!("{x:02x}")).collect();
        out.push_str(&format!("trace {trace}\n"));
        walk(r, spans, 1, &mut out);
    }
    out
}

fn string_value(v: &AnyValue) -> Option<String> {
    match v {
        AnyValue::StringValue(s) => Some(s.clone()),
        AnyValue::IntValue(i) => Some(i.to_string()),
        _ => None,
    }
}

fn attr(s: &Span, key: &str) -> Option<String> {
    s.attributes
        .iter()
        .find(|kv| kv.key == key)
        .and_then(|kv| string_value(kv.value.as_ref()?.value.as_ref()?))
}

#[tonic::async_trait]
impl TraceService for Received {
    async fn export(
        &self,
        req: tonic::Request<ExportTraceServiceRequest>,
    ) -> Result<tonic::Response<ExportTraceServiceResponse>, tonic::Status> {
        self.take(req.into_inner());
        Ok(tonic::Response::new(ExportTraceServiceResponse {
            partial_success: None,
        }))
    }
}

/// An OTLP/gRPC trace receiver on a free port: (endpoint, what it received).
async fn grpc_receiver() -> (String, Received) {
    let received = Received::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let service = TraceServiceServer::new(received.clone());
    tokio::spawn(async move {
        tonic::transport::Server::builder()
            .add_service(service)
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
            .await
            .unwrap();
    });
    (format!("http://{addr}"), received)
}

/// An OTLP/HTTP (protobuf) trace receiver at `/v1/traces` on a free port.
async fn http_receiver() -> (String, Received) {
    use prost::Message;
    let received = Received::default();
    let r = received.clone();
    let app = axum::Router::new().route(
        "/v1/traces",
        axum::routing::post(move |body: axum::body::Bytes| {
            let r = r.clone();
            async move {
                let req = ExportTraceServiceRequest::decode(body).unwrap();
                r.take(req);
                ExportTraceServiceResponse { partial_success: None }.encode_to_vec()
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (format!("http://{addr}"), received)
}

fn telemetry(endpoint: &str, protocol: OtlpProtocol, service: &str) -> TelemetryConfig {
    let mut t = warden::config::Config::load(None).unwrap().telemetry;
    t.otlp_endpoint = endpoint.to_string();
    t.otlp_protocol = protocol;
    t.service_name = service.to_string();
    t
}

const CLIENT_TRACE: &str = "4bf92f3577b34da6a3ce929d0e0e4736";
const CLIENT_SPAN: &str = "00f067aa0ba902b7";
const STREAM_TRACE: &str = "0af7651916cd43dd8448eb211c80319c";
const STREAM_SPAN: &str = "b7ad6b7169203331";

fn traceparent(trace: &str, span: &str) -> String {
    format!("00-{trace}-{span}-01")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn spans_reach_the_collector_with_the_callers_trace_and_the_job_phases() {
    let (endpoint, received) = grpc_receiver().await;
    let mut log = warden::config::Config::load(None).unwrap().log;
    log.filter = "info".into();
    let exported = telemetry(&endpoint, OtlpProtocol::Grpc, "warden-test");
    let telemetry = warden::telemetry::init(&log, &exported).unwrap();
    // The trainer in a process of its own, with a stream step traced in two.
    let server = TestServer::start_with(move |c| {
        c.jobs.isolation = warden::config::Isolation::Process;
        c.telemetry = exported;
        c.telemetry.stream_step_ratio = 0.5;
    })
    .await;

    // An upload and a job submission, both carrying the client's trace.
    let parent = traceparent(CLIENT_TRACE, CLIENT_SPAN);
    let bytes = warden::env::generate::generate_into(
        &warden::env::generate::GenerateSpec {
            env: "hazard-nav".into(),
            params: Default::default(),
            behavior: warden::env::behavior::BehaviorSpec::Mixed,
            episodes: 3,
            seed: 2,
            layout: Default::default(),
        },
        std::io::Cursor::new(Vec::new()),
        |_| {},
    )
    .unwrap()
    .0
    .into_inner();
    let resp = server
        .http
        .post(server.url("/v1/datasets?name=traced"))
        .bearer_auth(&server.admin)
        .header("traceparent", &parent)
        .body(bytes)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 201);
    let reply_parent = resp.headers()["traceparent"].to_str().unwrap().to_string();
    assert!(
        reply_parent.starts_with(&format!("00-{CLIENT_TRACE}-")),
        "the reply names the caller's trace: {reply_parent}"
    );
    let ds: serde_json::Value = resp.json().await.unwrap();
    let resp = server
        .http
        .post(server.url("/v1/jobs"))
        .bearer_auth(&server.admin)
        .header("traceparent", &parent)
        .json(&json!({"algorithm": "sdqc", "dataset": ds["id"], "seed": 1,
                      "config": {"preset": "tiny", "phase1": {"steps": 20}, "phase2": {"steps": 20}, "phase3": {"steps": 20}}}))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 201);
    let job: serde_json::Value = resp.json().await.unwrap();
    let job_id = job["id"].as_str().unwrap().to_string();
    let (_, done) = server.follow(&job_id).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let policy = done["policy"].as_str().unwrap().to_string();

    // One ActStream episode under another client trace.
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(5);
    let steps: Vec<pb::ActRequest> = (0..5)
        .map(|_| pb::ActRequest {
            policy: policy.clone(),
            observation: obs.clone(),
            ..Default::default()
        })
        .collect();
    let mut grpc = pb::policy_service_client::PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let mut req = tonic::Request::new(futures_util::stream::iter(steps));
    req.metadata_mut()
        .insert("authorization", format!("Bearer {}", server.admin).parse().unwrap());
    req.metadata_mut()
        .insert("traceparent", traceparent(STREAM_TRACE, STREAM_SPAN).parse().unwrap());
    let mut replies = grpc.act_stream(req).await.unwrap().into_inner();
    let mut n = 0;
    while let Some(r) = replies.message().await.unwrap() {
        assert!(!r.branch.is_empty());
        n += 1;
    }
    assert_eq!(n, 5);
    drop(replies);
    telemetry.flush().await;

    let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
    let spans = received
        .until("the upload, the job and the stream", |spans| {
            let names: Vec<&str> = spans.iter().map(|s| s.name.as_str()).collect();
            names.contains(&"POST /v1/datasets")
                && names.contains(&"job.attempt")
                && names.iter().filter(|n| n.starts_with("job.phase")).count() >= 4
                && names.iter().filter(|n| **n == "policy.act").count() >= 3
                && names.contains(&"trainer.process")
                && names.contains(&"warden.v1.PolicyService/ActStream")
        })
        .await;
    // The traces as received, as a tree (shown with --nocapture; docs/operations.md quotes it).
    eprintln!("{}", tree(&spans));
    let by_id: HashMap<String, &Span> = spans.iter().map(|s| (hex(&s.span_id), s)).collect();
    let named = |name: &str| -> Vec<&Span> { spans.iter().filter(|s| s.name == name).collect() };
    let parent_of = |s: &Span| by_id.get(&hex(&s.parent_span_id)).copied();

    // The upload: the client's trace, the request span a child of the client's span, and
    // receive / decode / store under `dataset.upload`.
    let post = named("POST /v1/datasets")[0];
    assert_eq!(hex(&post.trace_id), CLIENT_TRACE);
    assert_eq!(hex(&post.parent_span_id), CLIENT_SPAN);
    assert_eq!(attr(post, "http.route").as_deref(), Some("/v1/datasets"));
    assert_eq!(attr(post, "http.response.status_code").as_deref(), Some("201"));
    let upload = named("dataset.upload")[0];
    assert_eq!(hex(&upload.parent_span_id), hex(&post.span_id));
    assert_eq!(attr(upload, "transitions"), Some(ds["transitions"].to_string()));
    for child in ["dataset.receive", "dataset.decode", "dataset.store"] {
        let c = named(child);
        assert_eq!(c.len(), 1, "{child}");
        assert_eq!(
            hex(&c[0].parent_span_id),
            hex(&upload.span_id),
            "{child} under dataset.upload"
        );
    }

    // The job: the submission in the client's trace; the attempt a root span of its own,
    // linked to the submission, with one child per phase.
    let submit = named("POST /v1/jobs")[0];
    assert_eq!(hex(&submit.trace_id), CLIENT_TRACE);
    let attempt = named("job.attempt")
        .into_iter()
        .find(|s| attr(s, "job_id").as_deref() == Some(job_id.as_str()))
        .expect("the attempt's span carries the job id");
    assert!(attempt.parent_span_id.is_empty(), "an attempt is a root span");
    assert_eq!(attr(attempt, "algorithm").as_deref(), Some("sdqc"));
    assert!(
        attempt
            .links
            .iter()
            .any(|l| hex(&l.trace_id) == CLIENT_TRACE && hex(&l.span_id) == hex(&submit.span_id)),
        "the attempt links to the submitting request"
    );
    let phases: Vec<String> = spans
        .iter()
        .filter(|s| s.name.starts_with("job.phase") && s.trace_id == attempt.trace_id)
        .map(|s| {
            assert_eq!(parent_of(s).map(|p| p.name.as_str()), Some("job.attempt"), "{}", s.name);
            attr(s, "phase").unwrap_or_default()
        })
        .collect();
    for want in ["behaviour", "behaviour-actions", "critics", "policies"] {
        assert!(phases.iter().any(|p| p == want), "{want} in {phases:?}");
    }
    // The trainer process's own spans, exported by that process, under the attempt.
    let process = named("trainer.process")
        .into_iter()
        .find(|s| s.trace_id == attempt.trace_id)
        .expect("the trainer process exports its span into the attempt's trace");
    assert_eq!(hex(&process.parent_span_id), hex(&attempt.span_id));
    assert_eq!(attr(process, "job_id").as_deref(), Some(job_id.as_str()));
    assert!(attr(process, "process.pid").is_some() && attr(process, "peak_rss_bytes").is_some());
    let load = named("trainer.load_dataset")
        .into_iter()
        .find(|s| s.trace_id == attempt.trace_id)
        .expect("loading the dataset in the trainer process is a span");
    assert_eq!(hex(&load.parent_span_id), hex(&process.span_id));
    assert!(
        spans
            .iter()
            .filter(|s| s.trace_id == attempt.trace_id)
            .flat_map(|s| &s.events)
            .any(|e| e.name == "job event"),
        "checkpoints and other job events are span events of the attempt's trace"
    );

    // The stream: one server span in the caller's trace, one act child per request.
    let stream = named("warden.v1.PolicyService/ActStream")[0];
    assert_eq!(hex(&stream.trace_id), STREAM_TRACE);
    assert_eq!(hex(&stream.parent_span_id), STREAM_SPAN);
    assert_eq!(attr(stream, "rpc.system").as_deref(), Some("grpc"));
    assert_eq!(attr(stream, "steps").as_deref(), Some("5"));
    let acts: Vec<&Span> = named("policy.act")
        .into_iter()
        .filter(|s| s.parent_span_id == stream.span_id)
        .collect();
    assert_eq!(acts.len(), 3, "steps 0, 2 and 4 of 5 at stream_step_ratio 0.5");
    for a in acts {
        assert_eq!(attr(a, "policy").as_deref(), Some(policy.as_str()));
        assert!(
            matches!(attr(a, "branch").as_deref(), Some("REWARD" | "TRADEOFF" | "COST")),
            "{:?}",
            a.attributes
        );
        assert!(attr(a, "compute_us").is_some());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_protobuf_export_arrives_and_an_unreachable_collector_costs_spans_not_time() {
    use opentelemetry::trace::Tracer;
    // HTTP/protobuf: a bare endpoint gets /v1/traces, the resource names the service.
    let (endpoint, received) = http_receiver().await;
    let exporter = warden::telemetry::otlp::start(&telemetry(&endpoint, OtlpProtocol::Http, "warden-http")).unwrap();
    let tracer = exporter.tracer();
    tracer.in_span("http-export-check", |_| {});
    let flushing = exporter.clone();
    tokio::task::spawn_blocking(move || flushing.flush()).await.unwrap();
    received
        .until("the HTTP export", |s| s.iter().any(|s| s.name == "http-export-check"))
        .await;
    assert!(
        received.0.lock().unwrap().iter().any(|(svc, _)| svc == "warden-http"),
        "service.name from telemetry.service_name"
    );
    tokio::task::spawn_blocking(move || exporter.shutdown()).await.unwrap();

    // Nothing listens here: spans beyond the bound are dropped at once, the rest fail to
    // export; both are counted, and creating them never waits for the network.
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        format!("http://{}", l.local_addr().unwrap())
    };
    let metrics = warden::telemetry::prometheus();
    let dropped = |reason: &str| {
        let text = metrics.render();
        text.lines()
            .find(|l| l.starts_with("warden_otlp_spans_dropped_total") && l.contains(&format!("reason=\"{reason}\"")))
            .and_then(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    let (full0, failed0) = (dropped("queue_full"), dropped("export_failed"));
    let mut cfg = telemetry(&closed, OtlpProtocol::Grpc, "warden-unreachable");
    cfg.max_queued_spans = 8;
    let exporter = warden::telemetry::otlp::start(&cfg).unwrap();
    let tracer = exporter.tracer();
    for _ in 0..200 {
        tracer.in_span("unexported", |_| {});
    }
    let flushing = exporter.clone();
    tokio::task::spawn_blocking(move || flushing.flush()).await.unwrap();
    let (full, failed) = (dropped("queue_full") - full0, dropped("export_failed") - failed0);
    assert!(full >= 100.0, "queue_full drops {full} of 200 spans over a bound of 8");
    assert!(failed >= 1.0, "export_failed {failed}");
    assert!(full + failed <= 200.0);
    tokio::task::spawn_blocking(move || exporter.shutdown()).await.unwrap();
}

/// A free loopback port (bound, then released for the server to take).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn log_lines_of_a_traced_request_name_its_trace() {
    use std::io::BufRead;
    let (endpoint, received) = grpc_receiver().await;
    let dir = tempfile::tempdir().unwrap();
    let (rest, grpc) = (free_port(), free_port());
    /// Kills the server when the test ends, passing or not.
    struct Server(std::process::Child);
    impl Drop for Server {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_warden"))
        .args(["serve", "--rest-addr", &format!("127.0.0.1:{rest}"), "--grpc-addr"])
        .arg(format!("127.0.0.1:{grpc}"))
        .arg("--data-dir")
        .arg(dir.path())
        .env("WARDEN__LOG__FORMAT", "json")
        .env("WARDEN__JOBS__WORKERS", "0")
        .env("OTEL_EXPORTER_OTLP_ENDPOINT", &endpoint)
        .env("OTEL_SERVICE_NAME", "warden-logs")
        .env_remove("RUST_LOG")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let _server = Server(child);
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let http = reqwest::Client::new();
    let base = format!("http://127.0.0.1:{rest}");
    let deadline = Instant::now() + Duration::from_secs(30);
    while http.get(format!("{base}/readyz")).send().await.is_err() {
        assert!(Instant::now() < deadline, "warden serve did not start");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let token = std::fs::read_to_string(dir.path().join("admin.token")).unwrap();
    let resp = http
        .get(format!("{base}/v1/datasets"))
        .bearer_auth(token.trim())
        .header("traceparent", traceparent(CLIENT_TRACE, CLIENT_SPAN))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    // The request's log line (JSON) carries the caller's trace id in its span fields.
    let line = loop {
        let line = tokio::time::timeout_at(deadline.into(), rx.recv())
            .await
            .expect("no log line of the request within 30 s")
            .expect("the server's log ended");
        if line.contains("request done") && line.contains("/v1/datasets") {
            break line;
        }
    };
    let v: serde_json::Value = serde_json::from_str(&line).unwrap();
    assert_eq!(v["span"]["trace_id"], CLIENT_TRACE, "{line}");
    assert_eq!(v["span"]["span_id"].as_str().map(str::len), Some(16), "{line}");
    // The standard variables configured the export: the span arrives under that service name.
    received
        .until("the request span of `warden serve`", |s| {
            s.iter().any(|s| s.name == "GET /v1/datasets")
        })
        .await;
    assert!(received.0.lock().unwrap().iter().any(|(svc, _)| svc == "warden-logs"));
}
