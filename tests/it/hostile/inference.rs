//! Act calls above the size limits are refused before compute, naming the limit.

use serde_json::json;
use warden::pb;

use crate::common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_batches_above_the_limits_are_refused() {
    let server = TestServer::start_with(|c| {
        c.inference.max_batch = 64;
        c.inference.max_batch_candidates = 256;
    })
    .await;
    let ds = upload_generated(&server, "hazard-nav", 3, 2).await;
    let (_, j) = server
        .submit(json!({"algorithm": "fisor", "dataset": ds, "seed": 1, "config": {"preset": "tiny", "steps": 20, "candidates": 4}}))
        .await;
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let policy = job["policy"].as_str().unwrap().to_string();

    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(4);
    let mut grpc = pb::policy_service_client::PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {}", server.admin).parse().unwrap();
    let call = |n: usize, candidates: Option<u32>| {
        let mut req = tonic::Request::new(pb::ActBatchRequest {
            policy: policy.clone(),
            observations: vec![pb::Observation { values: obs.clone() }; n],
            options: Some(pb::ActOptions {
                seed: Some(7),
                candidates,
                ..Default::default()
            }),
        });
        req.metadata_mut().insert("authorization", auth.clone());
        req
    };
    // 64 observations × the policy's 4 candidates = 256: at both limits, served.
    let ok = grpc
        .act_batch(call(64, None))
        .await
        .expect("at the limits")
        .into_inner();
    assert_eq!(ok.replies.len(), 64);

    let err = grpc.act_batch(call(65, None)).await.expect_err("above max_batch");
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("inference.max_batch"), "{}", err.message());

    let err = grpc
        .act_batch(call(10, Some(32)))
        .await
        .expect_err("above max_batch_candidates");
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(
        err.message().contains("inference.max_batch_candidates") && err.message().contains("320"),
        "{}",
        err.message()
    );
    // The policy's own candidate count counts when the call names none: 65 × 4 > 256 is
    // refused above, and 60 × 4 = 240 is served.
    let ok = grpc
        .act_batch(call(60, None))
        .await
        .expect("under the limits")
        .into_inner();
    assert_eq!(ok.replies.len(), 60);
}

async fn train(server: &TestServer, ds: &str, steps: u64) -> (String, String) {
    let (_, j) = server
        .submit(json!({"algorithm": "bc-all", "dataset": ds, "seed": 1,
                       "config": {"preset": "tiny", "steps": steps, "checkpoint_every": 10}}))
        .await;
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    (
        job["id"].as_str().unwrap().to_string(),
        job["policy"].as_str().unwrap().to_string(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_policy_cache_is_bounded_pins_aliases_and_loads_a_checkpoint_once() {
    let server = TestServer::start_with(|c| c.inference.max_loaded_policies = 2).await;
    let ds = upload_generated(&server, "hazard-nav", 3, 2).await;
    let (_, a) = train(&server, &ds, 10).await;
    let (_, b) = train(&server, &ds, 20).await;
    let (job_c, c) = train(&server, &ds, 30).await;
    let w = server.warden().clone();
    w.move_alias("production", &a).await.expect("alias");
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(4);
    let opts = warden::service::policies::ActRequestOptions::default();
    for id in [&b, &c, &b, &c] {
        w.act(id, obs.clone(), &opts).await.expect("act");
        let (loaded, _) = w.policy_cache.stats();
        assert!(
            loaded.len() <= 2,
            "bounded by inference.max_loaded_policies: {loaded:?}"
        );
        assert!(loaded.contains(&a), "the alias's target stays loaded: {loaded:?}");
        assert!(loaded.contains(id), "the policy just used is loaded: {loaded:?}");
    }
    // The alias itself still serves, from the cache (no new load).
    let (_, before) = w.policy_cache.stats();
    w.act("production", obs.clone(), &opts).await.expect("act on the alias");
    assert_eq!(w.policy_cache.stats().1, before);

    // Eight concurrent calls for a checkpoint that is not loaded: one load (a replay of the
    // trainer), and every call is served by it.
    let ckpt =
        w.db.checkpoints(&job_c)
            .await
            .unwrap()
            .into_iter()
            .find(|r| r.step == 10)
            .expect("the step-10 checkpoint")
            .id;
    let (_, before) = w.policy_cache.stats();
    let calls = (0..8).map(|_| {
        let (w, ckpt, obs, opts) = (w.clone(), ckpt.clone(), obs.clone(), opts.clone());
        tokio::spawn(async move { w.act(&ckpt, obs, &opts).await })
    });
    for r in futures_util::future::join_all(calls).await {
        r.expect("task").expect("act on the checkpoint");
    }
    assert_eq!(
        w.policy_cache.stats().1,
        before + 1,
        "one load for eight concurrent calls"
    );
}
