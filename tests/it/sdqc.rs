//! SDQC through the job system: three phases, exact resume at each phase boundary, and the
//! gated deployment (branch from V_h^up / V_h^low, candidates, argmin Q_h).

use crate::common::*;
use serde_json::json;
use warden::algo::sdqc::SdqcRuntime;
use warden::algo::sdqc::gate::{Gate, SafeChoice, choose};

fn artifact(server: &TestServer, policy: &str) -> (warden::policy::artifact::Manifest, warden::algo::NamedBlobs) {
    warden::policy::artifact::read_dir(&server.dir.path().join("policies").join(policy)).expect("artifact verifies")
}

fn config() -> serde_json::Value {
    json!({"preset": "tiny", "checkpoint_every": 1000000,
           "phase1": {"steps": 40}, "phase2": {"steps": 40}, "phase3": {"steps": 40}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sdqc_trains_three_phases_resumes_at_boundaries_and_deploys() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "hazard-nav", 3, 4).await;
    let (_, r) = server
        .submit(json!({"algorithm": "sdqc", "dataset": ds, "seed": 6, "config": config()}))
        .await;
    let (events, reference) = server.follow(r["id"].as_str().unwrap()).await;
    assert_eq!(reference["state"], "succeeded", "{reference}");
    let phases: std::collections::BTreeSet<String> = events
        .iter()
        .filter(|(k, _)| k == "progress")
        .map(|(_, d)| d["phase"].as_str().unwrap().to_string())
        .collect();
    for p in ["behaviour", "behaviour-actions", "critics", "policies"] {
        assert!(phases.contains(p), "phase {p} missing from {phases:?}");
    }
    let boundaries: Vec<i64> = events
        .iter()
        .filter(|(k, _)| k == "checkpoint")
        .map(|(_, d)| d["step"].as_i64().unwrap())
        .collect();
    assert_eq!(boundaries, vec![40, 80, 120], "one checkpoint per phase boundary");
    // The result carries the last scalars of the final phase; the critic losses were reported.
    for k in ["pi_r_loss", "pi_h_loss", "pi_to_loss"] {
        assert!(reference["result"]["final"][k].as_f64().unwrap().is_finite(), "{k}");
    }
    let last_critics = events
        .iter()
        .rev()
        .find(|(k, d)| k == "progress" && d["phase"] == "critics")
        .unwrap();
    for k in [
        "contrastive_r",
        "contrastive_h",
        "q_h_loss",
        "v_low_loss",
        "v_up_loss",
        "v_r_loss",
        "q_r_loss",
    ] {
        assert!(last_critics.1["scalars"][k].as_f64().unwrap().is_finite(), "{k}");
    }

    // Failures in phase 2 and in phase 3 resume from the previous boundary and end bitwise equal,
    // under both training engines (the burn engine against its own uninterrupted run).
    let sha = |m: &warden::policy::artifact::Manifest| {
        m.files
            .iter()
            .map(|f| (f.name.clone(), f.sha256.clone()))
            .collect::<Vec<_>>()
    };
    let mut burn_config = config();
    burn_config["train_engine"] = json!("burn");
    let (_, j) = server
        .submit(json!({"algorithm": "sdqc", "dataset": ds, "seed": 6, "config": burn_config}))
        .await;
    let (_, burn_reference) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(burn_reference["state"], "succeeded", "{burn_reference}");
    let (mb, _) = artifact(&server, burn_reference["policy"].as_str().unwrap());
    let (mr, _) = artifact(&server, reference["policy"].as_str().unwrap());
    assert_ne!(sha(&mb), sha(&mr), "the engines round differently");
    for (engine, fail, resume) in [("fast", 45, 40), ("fast", 101, 80), ("burn", 101, 80)] {
        let mut c = config();
        c["fail_at_step"] = json!(fail);
        c["train_engine"] = json!(engine);
        let (_, j) = server
            .submit(json!({"algorithm": "sdqc", "dataset": ds, "seed": 6, "config": c}))
            .await;
        let (events, job) = server.follow(j["id"].as_str().unwrap()).await;
        assert_eq!(job["state"], "succeeded", "{job}");
        assert_eq!(job["attempts"], 2);
        let resumed = events.iter().find(|(k, _)| k == "resumed").expect("resumed");
        assert_eq!(resumed.1["step"], resume);
        let (ma, _) = artifact(&server, job["policy"].as_str().unwrap());
        let want = if engine == "fast" { &mr } else { &mb };
        assert_eq!(
            sha(&ma),
            sha(want),
            "{engine}: resumed at step {resume} must equal the uninterrupted run"
        );
    }

    // Deployment.
    let (m, files) = artifact(&server, reference["policy"].as_str().unwrap());
    assert_eq!(files.len(), 7);
    let mut rt = SdqcRuntime::load(&m.serving, &files, &burn::tensor::Device::flex()).expect("runtime");
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(3);
    let d = rt.deploy(&obs, 16, Gate::All, &mut warden::rng::rng(1));
    assert_eq!(d.branch, choose(d.v_up, d.v_low, Gate::All));
    // Where V_h^up ≤ 0 the default draws the policy's own sample; elsewhere 16 candidates.
    let want = if d.v_up <= 0.0 { 1 } else { 16 };
    assert_eq!(d.candidates.len(), want, "v_up {}", d.v_up);
    assert_eq!(d.q_h, d.candidates.iter().map(|c| c.1).fold(f32::INFINITY, f32::min));
    let mut filtered = SdqcRuntime::load(&m.serving, &files, &burn::tensor::Device::flex()).expect("runtime");
    filtered.set_safe_choice(SafeChoice::MinCost);
    let f = filtered.deploy(&obs, 16, Gate::All, &mut warden::rng::rng(1));
    assert_eq!(f.candidates.len(), 16, "the papers' filter everywhere");
    assert_eq!(f.q_h, f.candidates.iter().map(|c| c.1).fold(f32::INFINITY, f32::min));
    assert!(d.action.iter().all(|a| (-1.0..=1.0).contains(a)));
    assert_eq!(
        rt.deploy(&obs, 16, Gate::All, &mut warden::rng::rng(1)),
        d,
        "seeded sampling is reproducible"
    );
    for gate in [Gate::Reward, Gate::Tradeoff, Gate::Cost] {
        let forced = rt.deploy(&obs, 4, gate, &mut warden::rng::rng(2));
        assert_eq!(forced.branch, choose(d.v_up, d.v_low, gate));
    }
    let e = warden::env::eval::evaluate(env.as_mut(), &mut rt, 1, 2, None);
    let total: u64 = e.branch_counts.values().sum();
    assert_eq!(total, 300, "every step reports its branch");
}
