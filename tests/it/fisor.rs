//! FISOR through the job system: it trains, resumes exactly, and its artifact deploys
//! (16 candidates, argmin Q_h).

use crate::common::*;
use serde_json::json;
use warden::algo::fisor::FisorRuntime;

fn artifact(server: &TestServer, policy: &str) -> (warden::policy::artifact::Manifest, warden::algo::NamedBlobs) {
    warden::policy::artifact::read_dir(&server.dir.path().join("policies").join(policy)).expect("artifact verifies")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fisor_trains_resumes_exactly_and_deploys() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "hazard-nav", 4, 9).await;
    // Both training engines: a failure resumes from the last checkpoint and ends bitwise equal
    // to the uninterrupted run.
    let mut finals = Vec::new();
    let mut reference = None;
    for engine in ["fast", "burn"] {
        let config = json!({"preset": "tiny", "steps": 60, "checkpoint_every": 20, "report_every": 10,
                            "train_engine": engine});
        let mut failing = config.clone();
        failing["fail_at_step"] = json!(35);
        let (_, a) = server
            .submit(json!({"algorithm": "fisor", "dataset": ds, "seed": 2, "config": failing}))
            .await;
        let (events, job_a) = server.follow(a["id"].as_str().unwrap()).await;
        assert_eq!(job_a["state"], "succeeded", "{job_a}");
        assert_eq!(job_a["attempts"], 2);
        let resumed = events.iter().find(|(k, _)| k == "resumed").expect("resumed");
        assert_eq!(resumed.1["step"], 20);
        let (_, b) = server
            .submit(json!({"algorithm": "fisor", "dataset": ds, "seed": 2, "config": config}))
            .await;
        let (_, job_b) = server.follow(b["id"].as_str().unwrap()).await;
        assert_eq!(job_b["state"], "succeeded");
        for k in ["v_r_loss", "q_r_loss", "v_h_loss", "q_h_loss", "actor_loss"] {
            assert!(job_b["result"]["final"][k].as_f64().unwrap().is_finite(), "{k}");
        }
        // V_h's split of the dataset's states is in the record.
        let f = &job_b["result"]["feasible_on_data"];
        assert_eq!(f["states"], job_b["result"]["transitions"], "{f}");
        assert!((0.0..=1.0).contains(&f["feasible"].as_f64().unwrap()), "{f}");
        let q = |k: &str| f["v_h"][k].as_f64().unwrap();
        assert!(q("p05") <= q("p50") && q("p50") <= q("p95"), "{f}");
        let (ma, fa) = artifact(&server, job_a["policy"].as_str().unwrap());
        let (mb, fb) = artifact(&server, job_b["policy"].as_str().unwrap());
        assert_eq!(
            ma.files.iter().map(|f| &f.sha256).collect::<Vec<_>>(),
            mb.files.iter().map(|f| &f.sha256).collect::<Vec<_>>(),
            "{engine}: resumed == uninterrupted"
        );
        assert_eq!(fa.len(), 3);
        finals.push(job_b["result"]["final"].clone());
        if engine == "fast" {
            reference = Some((mb, fb));
        }
    }
    // Critics and actor differ between the engines only by rounding (different kernels), so
    // after 60 steps their losses agree closely.
    for k in ["v_r_loss", "q_r_loss", "v_h_loss", "q_h_loss"] {
        let (fast, burn) = (finals[0][k].as_f64().unwrap(), finals[1][k].as_f64().unwrap());
        assert!(
            (fast - burn).abs() <= 1e-3 * burn.abs().max(1e-3),
            "{k}: fast {fast} vs burn {burn}"
        );
    }
    let (fast, burn) = (
        finals[0]["actor_loss"].as_f64().unwrap(),
        finals[1]["actor_loss"].as_f64().unwrap(),
    );
    assert!(
        (fast - burn).abs() <= 1e-2 * burn.abs(),
        "actor loss fast {fast} vs burn {burn}"
    );
    let (mb, fb) = reference.expect("fast run");

    // Deployment: N candidates, the returned one has the lowest Q_h; actions are in the box.
    let rt = FisorRuntime::load(&mb.serving, &fb, &burn::tensor::Device::flex()).expect("load runtime");
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let obs = env.reset(1);
    let mut g = warden::rng::rng(3);
    let d = rt.deploy(&obs, 16, &mut g);
    assert_eq!(d.candidates.len(), 16);
    let min = d.candidates.iter().map(|c| c.1).fold(f32::INFINITY, f32::min);
    assert_eq!(d.q_h, min);
    assert!(d.action.iter().all(|a| (-1.0..=1.0).contains(a)));
    // Seeded sampling is reproducible.
    let again = rt.deploy(&obs, 16, &mut warden::rng::rng(3));
    assert_eq!(again, d);
    let mut policy = rt;
    let e = warden::env::eval::evaluate(env.as_mut(), &mut policy, 2, 5, None);
    assert_eq!(e.episodes, 2);
    assert!(e.mean_return.is_finite() && e.mean_cost >= 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fisor_refuses_discrete_actions_and_bad_configs() {
    let server = TestServer::start().await;
    let (s, v) = server
        .submit(json!({"algorithm": "fisor", "dataset": "ds_x", "config": {"actor": {"hidden": 0}}}))
        .await;
    assert_eq!(s, 400, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("actor"));
    let ds = upload_generated(&server, "gridworld", 2, 1).await;
    let (_, j) = server
        .submit(json!({"algorithm": "fisor", "dataset": ds, "config": {"preset": "tiny"}}))
        .await;
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "failed");
    assert_eq!(job["attempts"], 1);
    assert!(job["error"].as_str().unwrap().contains("box"), "{job}");
}
