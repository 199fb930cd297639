//! Serving trained policies over REST and gRPC: the served action equals the in-process
//! runtime's for the same seed (bitwise), absent fields are null, bad input is refused.

use crate::common::*;
use serde_json::json;
use warden::pb;
use warden::policy::runtime::{ActOptions, LoadedPolicy};

async fn train(server: &TestServer, algorithm: &str, ds: &str, config: serde_json::Value) -> String {
    let (_, j) = server
        .submit(json!({"algorithm": algorithm, "dataset": ds, "seed": 1, "config": config}))
        .await;
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    job["policy"].as_str().unwrap().to_string()
}

type Grpc = pb::policy_service_client::PolicyServiceClient<tonic::transport::Channel>;

/// Sends one episode over ActStream and returns the replies' seeds in order.
async fn stream_seeds(
    grpc: &mut Grpc,
    auth: &tonic::metadata::MetadataValue<tonic::metadata::Ascii>,
    steps: Vec<pb::ActRequest>,
) -> Vec<u64> {
    let mut req = tonic::Request::new(futures_util::stream::iter(steps));
    req.metadata_mut().insert("authorization", auth.clone());
    let mut replies = grpc.act_stream(req).await.unwrap().into_inner();
    let mut seeds = Vec::new();
    while let Some(r) = replies.message().await.unwrap() {
        seeds.push(r.seed);
    }
    seeds
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_actions_match_the_runtime_for_every_algorithm() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "hazard-nav", 3, 2).await;
    let tiny3 = json!({"preset": "tiny", "phase1": {"steps": 20}, "phase2": {"steps": 20}, "phase3": {"steps": 20}});
    let policies = [
        (
            "bc-all",
            train(&server, "bc-all", &ds, json!({"preset": "tiny", "steps": 50})).await,
        ),
        (
            "fisor",
            train(&server, "fisor", &ds, json!({"preset": "tiny", "steps": 30})).await,
        ),
        ("sdqc", train(&server, "sdqc", &ds, tiny3).await),
        (
            "bplc",
            train(
                &server,
                "bplc",
                &ds,
                json!({"preset": "tiny", "budget": 0.05, "iterations": 2,
                       "neural": {"fqi_rounds": 2, "fqe_rounds": 2, "steps_per_round": 10}}),
            )
            .await,
        ),
    ];
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(4);
    let infer = server
        .warden()
        .create_token("loop", warden::auth::Scopes(vec![warden::auth::Scope::Infer]))
        .await
        .unwrap()
        .secret;
    let mut grpc = pb::policy_service_client::PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {infer}").parse().unwrap();
    for (alg, id) in &policies {
        let local = LoadedPolicy::load_dir(
            &server.dir.path().join("policies").join(id),
            &burn::tensor::Device::flex(),
        )
        .unwrap();
        let expect = local.act(
            &obs,
            &ActOptions {
                seed: 7,
                ..Default::default()
            },
        );

        let resp = server
            .http
            .post(server.url(&format!("/v1/policies/{id}/act")))
            .bearer_auth(&infer)
            .json(&json!({"observation": obs, "seed": 7}))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status().as_u16(), 200, "{alg}");
        let v: serde_json::Value = resp.json().await.unwrap();
        let action: Vec<f32> = v["action"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(action, expect.action, "{alg}: REST action must equal the runtime's");
        assert_eq!(v["policy"], id.as_str());
        assert_eq!(v["seed"], 7);
        match *alg {
            "bc-all" => {
                assert_eq!(v["branch"], "NONE");
                assert!(
                    v["v_h_low"].is_null() && v["v_h_up"].is_null() && v["q_h"].is_null(),
                    "{v}"
                );
            }
            "fisor" => {
                assert_eq!(v["branch"], "NONE");
                assert!(v["v_h_low"].is_null() && v["q_h"].is_number());
            }
            "bplc" => {
                assert_eq!(v["branch"], "NONE");
                assert!(v["v_h_low"].is_null() && v["q_h"].is_null(), "{v}");
                // A discretized action: each dimension at −1, 0 or 1 (3 levels on [−1, 1]).
                assert!(action.iter().all(|a| [-1.0, 0.0, 1.0].contains(a)), "{v}");
            }
            _ => {
                assert!(["REWARD", "TRADEOFF", "COST"].contains(&v["branch"].as_str().unwrap()));
                assert!(v["v_h_low"].is_number() && v["v_h_up"].is_number() && v["q_h"].is_number());
            }
        }

        let mut req = tonic::Request::new(pb::ActRequest {
            policy: id.clone(),
            observation: obs.clone(),
            options: Some(pb::ActOptions {
                seed: Some(7),
                ..Default::default()
            }),
        });
        req.metadata_mut().insert("authorization", auth.clone());
        let reply = grpc.act(req).await.unwrap().into_inner();
        assert_eq!(
            reply.action, expect.action,
            "{alg}: gRPC action must equal the runtime's"
        );
        assert_eq!(reply.v_h_low, expect.v_h_low);
        assert_eq!(reply.q_h, expect.q_h);
        let branch = match expect.branch.map(|b| b.as_str()) {
            None => pb::Branch::None,
            Some("REWARD") => pb::Branch::Reward,
            Some("TRADEOFF") => pb::Branch::Tradeoff,
            Some(_) => pb::Branch::Cost,
        };
        assert_eq!(
            (reply.gate_branch(), reply.branch.as_str()),
            (branch, branch.as_str_name().trim_start_matches("BRANCH_")),
            "{alg}"
        );

        // An episode over ActStream: one reply per request, in order.
        let steps: Vec<pb::ActRequest> = (0..5u64)
            .map(|i| pb::ActRequest {
                policy: id.clone(),
                observation: obs.clone(),
                options: Some(pb::ActOptions {
                    seed: Some(100 + i),
                    ..Default::default()
                }),
            })
            .collect();
        let seeds = stream_seeds(&mut grpc, &auth, steps).await;
        assert_eq!(seeds, vec![100, 101, 102, 103, 104], "{alg}");

        // Without seeds, the server draws them; a mixture policy (BPLC) keeps the first for the
        // whole episode, so the episode follows one member.
        let steps: Vec<pb::ActRequest> = (0..4)
            .map(|_| pb::ActRequest {
                policy: id.clone(),
                observation: obs.clone(),
                options: None,
            })
            .collect();
        let seeds = stream_seeds(&mut grpc, &auth, steps).await;
        let distinct: std::collections::BTreeSet<u64> = seeds.iter().copied().collect();
        if *alg == "bplc" {
            assert_eq!(distinct.len(), 1, "one seed per episode: {seeds:?}");
        } else {
            assert_eq!(distinct.len(), 4, "{alg}: a fresh seed per step: {seeds:?}");
        }

        let mut req = tonic::Request::new(pb::ActBatchRequest {
            policy: id.clone(),
            observations: vec![pb::Observation { values: obs.clone() }; 3],
            options: Some(pb::ActOptions {
                seed: Some(7),
                ..Default::default()
            }),
        });
        req.metadata_mut().insert("authorization", auth.clone());
        let batch = grpc.act_batch(req).await.unwrap().into_inner();
        assert_eq!(batch.replies.len(), 3);
        assert_eq!(batch.replies[0].action, expect.action);
    }

    // Bad input.
    let id = &policies[0].1;
    let resp = server
        .http
        .post(server.url(&format!("/v1/policies/{id}/act")))
        .bearer_auth(&infer)
        .json(&json!({"observation": [0.0, 1.0]}))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 400);
    let v: serde_json::Value = resp.json().await.unwrap();
    assert!(
        v["error"]["message"].as_str().unwrap().contains("expected 34 values"),
        "{v}"
    );
    let resp = server
        .http
        .post(server.url("/v1/policies/pol_nope/act"))
        .bearer_auth(&infer)
        .json(&json!({"observation": obs}))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 404);
    let resp = server
        .http
        .post(server.url(&format!("/v1/policies/{id}/act")))
        .bearer_auth(&server.admin)
        .json(&json!({"observation": obs, "gate": "sometimes"}))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 400);
    let read = server
        .warden()
        .create_token("r", warden::auth::Scopes(vec![warden::auth::Scope::Read]))
        .await
        .unwrap()
        .secret;
    let resp = server
        .http
        .post(server.url(&format!("/v1/policies/{id}/act")))
        .bearer_auth(&read)
        .json(&json!({"observation": obs}))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 403);
    let mut bad = obs.clone();
    bad[3] = f32::NAN;
    let mut req = tonic::Request::new(pb::ActRequest {
        policy: id.clone(),
        observation: bad,
        options: None,
    });
    req.metadata_mut().insert("authorization", auth.clone());
    let err = grpc.act(req).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("not finite"), "{}", err.message());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn aliases_move_after_warming_roll_back_and_streams_keep_their_version() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "velocity-runner", 3, 2).await;
    let a = train(&server, "bc-all", &ds, json!({"preset": "tiny", "steps": 20})).await;
    let b = train(&server, "fisor", &ds, json!({"preset": "tiny", "steps": 20})).await;
    let c = train(&server, "bc-safe", &ds, json!({"preset": "tiny", "steps": 20})).await;
    let put = |name: &str, policy: &str| {
        server
            .http
            .put(server.url(&format!("/v1/aliases/{name}")))
            .bearer_auth(&server.admin)
            .json(&json!({"policy": policy}))
            .send()
    };
    let act = |who: &str| {
        server
            .http
            .post(server.url(&format!("/v1/policies/{who}/act")))
            .bearer_auth(&server.admin)
            .json(&json!({"observation": [0.1, 0.0], "seed": 1}))
            .send()
    };
    let r = put("production", &a).await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let v: serde_json::Value = act("production").await.unwrap().json().await.unwrap();
    assert_eq!(v["policy"], a.as_str());

    // A stream opened on the alias keeps its version when the alias moves mid-episode.
    let mut grpc = pb::policy_service_client::PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::ActRequest>(4);
    let step = || pb::ActRequest {
        policy: "production".into(),
        observation: vec![0.1, 0.0],
        options: None,
    };
    tx.send(step()).await.unwrap();
    let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
    req.metadata_mut()
        .insert("authorization", format!("Bearer {}", server.admin).parse().unwrap());
    let mut replies = grpc.act_stream(req).await.unwrap().into_inner();
    assert_eq!(replies.message().await.unwrap().unwrap().policy, a);
    let r = put("production", &b).await.unwrap();
    let moved: serde_json::Value = r.json().await.unwrap();
    assert_eq!(moved["previous"], a.as_str());
    tx.send(step()).await.unwrap();
    assert_eq!(
        replies.message().await.unwrap().unwrap().policy,
        a,
        "the episode stays on its version"
    );
    drop(tx);
    let v: serde_json::Value = act("production").await.unwrap().json().await.unwrap();
    assert_eq!(v["policy"], b.as_str(), "new calls use the new target");
    assert!(v["q_h"].is_number());

    // A policy that cannot load leaves the alias where it was.
    std::fs::write(
        server.dir.path().join("policies").join(&c).join("policy.bpk"),
        b"garbage",
    )
    .unwrap();
    let r = put("production", &c).await.unwrap();
    assert_eq!(r.status().as_u16(), 500);
    let r = put("production", "pol_missing").await.unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let (_, info) = server.get_json("/v1/aliases/production").await;
    assert_eq!(info["policy"], b.as_str());
    assert_eq!(info["history"].as_array().unwrap().len(), 2);

    // Rollback returns to the previous target; bad names are refused.
    let r = server
        .http
        .post(server.url("/v1/aliases/production/rollback"))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let v: serde_json::Value = act("production").await.unwrap().json().await.unwrap();
    assert_eq!(v["policy"], a.as_str());
    assert_eq!(put("pol_sneaky", &a).await.unwrap().status().as_u16(), 400);
    assert_eq!(put("Prod", &a).await.unwrap().status().as_u16(), 400);
    let read = server
        .warden()
        .create_token("r", warden::auth::Scopes(vec![warden::auth::Scope::Read]))
        .await
        .unwrap()
        .secret;
    let r = server
        .http
        .put(server.url("/v1/aliases/x"))
        .bearer_auth(&read)
        .json(&json!({"policy": a}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn policies_are_listed_and_fetched_by_id_or_alias() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "velocity-runner", 2, 3).await;
    let a = train(&server, "bc-all", &ds, json!({"preset": "tiny", "steps": 10})).await;
    let r = server
        .http
        .put(server.url("/v1/aliases/staging"))
        .bearer_auth(&server.admin)
        .json(&json!({"policy": a}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let (s1, by_id) = server.get_json(&format!("/v1/policies/{a}")).await;
    let (s2, by_alias) = server.get_json("/v1/policies/staging").await;
    assert_eq!((s1, s2), (200, 200));
    assert_eq!(by_id, by_alias);
    assert_eq!(by_id["algorithm"], "bc-all");
    let (_, list) = server.get_json("/v1/aliases").await;
    assert_eq!(list["aliases"][0]["name"], "staging");
    assert_eq!(server.get_json("/v1/policies/unknown-alias").await.0, 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn startup_aliases_gate_readiness_and_overload_is_refused_at_once() {
    let server = TestServer::start_with(|c| {
        c.inference.max_concurrent = 2;
        c.inference.startup_aliases = vec!["production".into()];
    })
    .await;
    // Not ready until the alias loads; once the startup task has tried, the reason names the
    // alias (before its first try it says "not loaded yet" — wait for the try, bounded).
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        let r = server.http.get(server.url("/readyz")).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 503);
        let body: serde_json::Value = r.json().await.unwrap();
        assert_eq!(body["status"], "not_ready");
        let reason = body["pending_aliases"]["production"].as_str().unwrap().to_string();
        if reason.contains("production") {
            break;
        }
        assert_eq!(reason, "not loaded yet", "{body}");
        assert!(
            std::time::Instant::now() < deadline,
            "the startup task never tried: {body}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }

    let ds = upload_generated(&server, "hazard-nav", 2, 1).await;
    let policy = train(&server, "bc-all", &ds, json!({"preset": "tiny", "steps": 20})).await;
    let r = server
        .http
        .put(server.url("/v1/aliases/production"))
        .bearer_auth(&server.admin)
        .json(&json!({"policy": policy}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // The startup task retries every 2 s; wait for the condition (bounded), not for a time.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        let r = server.http.get(server.url("/readyz")).send().await.unwrap();
        if r.status().as_u16() == 200 {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "never became ready");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }

    // With every inference slot taken, calls are refused at once — REST 429, gRPC
    // RESOURCE_EXHAUSTED — and served again when a slot frees up.
    let held = server.warden().infer_slots.clone().try_acquire_many_owned(2).unwrap();
    let act = || {
        server
            .http
            .post(server.url("/v1/policies/production/act"))
            .bearer_auth(&server.admin)
            .json(&json!({"observation": vec![0.0f32; 34]}))
            .send()
    };
    let r = act().await.unwrap();
    assert_eq!(r.status().as_u16(), 429);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "resource_exhausted");
    assert!(v["error"]["message"].as_str().unwrap().contains("max_concurrent"));
    let mut grpc = pb::policy_service_client::PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let mut req = tonic::Request::new(pb::ActRequest {
        policy: "production".into(),
        observation: vec![0.0; 34],
        options: None,
    });
    req.metadata_mut()
        .insert("authorization", format!("Bearer {}", server.admin).parse().unwrap());
    let e = grpc.act(req).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    drop(held);
    assert_eq!(act().await.unwrap().status().as_u16(), 200);
    // Queue and compute time per policy, and the rejections, are exported — labelled by the
    // alias the calls named, not the id behind it.
    let m = server.metrics_text().await;
    for name in [
        "warden_act_rejected_total",
        "warden_act_queue_seconds",
        "warden_act_compute_seconds",
    ] {
        assert!(
            m.lines()
                .any(|l| l.starts_with(name) && l.contains("policy=\"production\"")),
            "{name} for the alias `production` missing"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alias_moves_under_concurrent_load_lose_no_request() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "hazard-nav", 2, 4).await;
    let a = train(&server, "bc-all", &ds, json!({"preset": "tiny", "steps": 20})).await;
    let b = train(&server, "bc-all", &ds, json!({"preset": "tiny", "steps": 40})).await;
    let put = |target: String| {
        let (http, url, token) = (
            server.http.clone(),
            server.url("/v1/aliases/live"),
            server.admin.clone(),
        );
        async move {
            http.put(url)
                .bearer_auth(token)
                .json(&json!({"policy": target}))
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }
    };
    assert_eq!(put(a.clone()).await, 200);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut clients = Vec::new();
    for _ in 0..4 {
        let (http, url, token, stop) = (
            server.http.clone(),
            server.url("/v1/policies/live/act"),
            server.admin.clone(),
            stop.clone(),
        );
        clients.push(tokio::spawn(async move {
            let mut seen = Vec::new();
            // At least a few calls per client, then until the moves are done.
            while seen.len() < 5 || !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let r = http
                    .post(&url)
                    .bearer_auth(&token)
                    .json(&json!({"observation": vec![0.0f32; 34]}))
                    .send()
                    .await
                    .unwrap();
                assert_eq!(r.status().as_u16(), 200, "no request is lost during a move");
                let v: serde_json::Value = r.json().await.unwrap();
                let action: Vec<f32> = serde_json::from_value(v["action"].clone()).unwrap();
                seen.push((v["policy"].as_str().unwrap().to_string(), action));
            }
            seen
        }));
    }
    for target in [&b, &a, &b] {
        assert_eq!(put(target.clone()).await, 200);
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    // BC is deterministic: each reply's action must be exactly what the policy it names
    // computes, so no reply mixes the two versions.
    let expected = |id: &str| {
        let p = LoadedPolicy::load_dir(
            &server.dir.path().join("policies").join(id),
            &burn::tensor::Device::flex(),
        )
        .unwrap();
        p.act(&[0.0f32; 34], &ActOptions::default()).action
    };
    let (ea, eb) = (expected(&a), expected(&b));
    assert_ne!(ea, eb, "the two versions act differently");
    for c in clients {
        let seen = c.await.unwrap();
        for (p, action) in seen {
            let want = if p == a {
                &ea
            } else if p == b {
                &eb
            } else {
                panic!("unknown version {p}")
            };
            assert_eq!(&action, want, "reply from {p} carries {p}'s action");
        }
    }
    // After the last move every new call is served by its target.
    let r = server
        .http
        .post(server.url("/v1/policies/live/act"))
        .bearer_auth(&server.admin)
        .json(&json!({"observation": vec![0.0f32; 34]}))
        .send()
        .await
        .unwrap();
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["policy"], b.as_str());
}
