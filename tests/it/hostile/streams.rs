//! Open streams cannot be held forever: ActStream ends after `inference.max_stream_requests`
//! requests or `stream_idle_timeout_secs` without one, and a revoked token ends its open
//! ActStream, WatchJob and SSE streams within 5 s (they re-check it every 2 s).

use std::time::Duration;

use futures_util::StreamExt;
use serde_json::json;
use warden::auth::{Scope, Scopes};
use warden::pb;

use crate::common::*;

/// The spec's bound on how long a revoked token's stream may stay open.
const REVOKED_WITHIN: Duration = Duration::from_secs(5);

type Requests = tokio::sync::mpsc::UnboundedSender<pb::ActRequest>;

async fn open_stream(server: &TestServer, token: &str) -> (Requests, tonic::Streaming<pb::ActReply>) {
    let mut grpc = pb::policy_service_client::PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let mut req = tonic::Request::new(tokio_stream::wrappers::UnboundedReceiverStream::new(rx));
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {token}").parse().unwrap();
    req.metadata_mut().insert("authorization", auth);
    let replies = grpc.act_stream(req).await.expect("stream opens").into_inner();
    (tx, replies)
}

async fn setup(idle_secs: u64, max_requests: u64) -> (TestServer, String, Vec<f32>) {
    let server = TestServer::start_with(|c| {
        c.inference.stream_idle_timeout_secs = idle_secs;
        c.inference.max_stream_requests = max_requests;
    })
    .await;
    let ds = upload_generated(&server, "hazard-nav", 3, 2).await;
    let (_, j) = server
        .submit(json!({"algorithm": "bc-all", "dataset": ds, "seed": 1, "config": {"preset": "tiny", "steps": 10}}))
        .await;
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(4);
    (server, job["policy"].as_str().unwrap().to_string(), obs)
}

/// For `timeout(..).unwrap_or_else`: a stream still open past the bound fails the test.
fn within<T>(what: &'static str) -> impl FnOnce(tokio::time::error::Elapsed) -> T {
    move |_| panic!("{what} still open {REVOKED_WITHIN:?} after the revocation")
}

fn request(policy: &str, obs: &[f32]) -> pb::ActRequest {
    pb::ActRequest {
        policy: policy.to_string(),
        observation: obs.to_vec(),
        options: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_act_stream_ends_at_its_length_limit_and_when_idle() {
    let (server, policy, obs) = setup(1, 3).await;
    let (tx, mut replies) = open_stream(&server, &server.admin).await;
    for _ in 0..3 {
        tx.send(request(&policy, &obs)).unwrap();
        replies.message().await.expect("a reply").expect("not ended");
    }
    tx.send(request(&policy, &obs)).unwrap();
    let err = replies
        .message()
        .await
        .expect_err("the fourth request is past the limit");
    assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err}");
    assert!(err.message().contains("inference.max_stream_requests"), "{err}");

    // A stream that goes quiet is closed by the server (1 s here), not held open.
    let (tx, mut replies) = open_stream(&server, &server.admin).await;
    tx.send(request(&policy, &obs)).unwrap();
    replies.message().await.expect("a reply").expect("not ended");
    let err = replies.message().await.expect_err("closed when idle");
    assert_eq!(err.code(), tonic::Code::DeadlineExceeded, "{err}");
    assert!(err.message().contains("inference.stream_idle_timeout_secs"), "{err}");
    drop(tx);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_token_ends_its_open_streams() {
    let (server, policy, obs) = setup(300, 1_000_000).await;
    let w = server.warden().clone();
    let token = w
        .create_token("loop", Scopes(vec![Scope::Infer, Scope::Read]))
        .await
        .unwrap();

    // ActStream, working before the revocation.
    let (tx, mut replies) = open_stream(&server, &token.secret).await;
    tx.send(request(&policy, &obs)).unwrap();
    replies.message().await.expect("a reply").expect("not ended");

    // WatchJob and SSE on a job that runs long (cancelled at the end).
    let ds = upload_generated(&server, "hazard-nav", 2, 3).await;
    let (_, long) = server
        .submit(json!({"algorithm": "bc-all", "dataset": ds, "config": {"preset": "tiny", "steps": 100_000_000u64}}))
        .await;
    let job_id = long["id"].as_str().unwrap().to_string();
    let mut jobs = pb::job_service_client::JobServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let mut req = tonic::Request::new(pb::WatchJobRequest {
        id: job_id.clone(),
        after_event: 0,
    });
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {}", token.secret).parse().unwrap();
    req.metadata_mut().insert("authorization", auth);
    let mut watch = jobs.watch_job(req).await.expect("watch opens").into_inner();
    let sse = server
        .http
        .get(server.url(&format!("/v1/jobs/{job_id}/events")))
        .bearer_auth(&token.secret)
        .send()
        .await
        .unwrap();
    assert_eq!(sse.status(), 200);
    let mut sse = sse.bytes_stream();

    let revoked = tokio::time::Instant::now();
    w.revoke_token(&token.info.id).await.unwrap();

    let err = tokio::time::timeout(REVOKED_WITHIN, replies.message())
        .await
        .unwrap_or_else(within("ActStream"))
        .expect_err("ActStream ends with an error");
    assert_eq!(err.code(), tonic::Code::Unauthenticated, "{err}");
    let err = loop {
        match tokio::time::timeout(REVOKED_WITHIN.saturating_sub(revoked.elapsed()), watch.message())
            .await
            .unwrap_or_else(within("WatchJob"))
        {
            Ok(Some(_event)) => continue,
            Ok(None) => panic!("WatchJob ended without saying why"),
            Err(e) => break e,
        }
    };
    assert_eq!(err.code(), tonic::Code::Unauthenticated, "{err}");
    let mut text = String::new();
    while !text.contains("event: error") {
        let chunk = tokio::time::timeout(REVOKED_WITHIN.saturating_sub(revoked.elapsed()), sse.next())
            .await
            .unwrap_or_else(within("SSE events"))
            .expect("the SSE stream says why it ends")
            .unwrap();
        text.push_str(&String::from_utf8_lossy(&chunk));
    }
    assert!(text.contains("stream ended"), "{text}");
    drop(tx);
    w.cancel_job(&job_id).await.expect("cancel the long job");
}

/// Reads an SSE response to its end; returns the event names seen.
async fn sse_events(resp: reqwest::Response) -> Vec<String> {
    let mut text = String::new();
    let mut body = resp.bytes_stream();
    while let Some(chunk) = tokio::time::timeout(Duration::from_secs(120), body.next())
        .await
        .expect("the job's events keep coming until it ends")
    {
        text.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
    }
    text.lines()
        .filter_map(|l| l.strip_prefix("event: ").map(str::to_string))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_watchers_are_capped_and_released_when_they_end() {
    let server = TestServer::start_with(|c| c.server.max_watchers = 2).await;
    let ds = upload_generated(&server, "hazard-nav", 3, 2).await;
    let (_, j) = server
        .submit(json!({"algorithm": "bc-all", "dataset": ds, "seed": 1, "config": {"preset": "tiny", "steps": 400}}))
        .await;
    let id = j["id"].as_str().unwrap().to_string();
    let open = || {
        server
            .http
            .get(server.url(&format!("/v1/jobs/{id}/events")))
            .bearer_auth(&server.admin)
            .send()
    };
    let (a, b) = (open().await.unwrap(), open().await.unwrap());
    assert_eq!((a.status().as_u16(), b.status().as_u16()), (200, 200));
    let third = open().await.unwrap();
    assert_eq!(third.status().as_u16(), 429);
    let v: serde_json::Value = third.json().await.unwrap();
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .contains("server.max_watchers"),
        "{v}"
    );
    // Both watchers follow the job to its end, then their slots are free again.
    for events in [sse_events(a).await, sse_events(b).await] {
        assert_eq!(events.last().map(String::as_str), Some("end"), "{events:?}");
        assert!(events.iter().any(|e| e == "progress"), "{events:?}");
    }
    let again = open().await.unwrap();
    assert_eq!(again.status().as_u16(), 200);
    assert_eq!(sse_events(again).await.last().map(String::as_str), Some("end"));
}
