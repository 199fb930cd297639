//! COPO and BPLC on gridworld datasets: the learned projection lands on the exact one, λ
//! behaves (0 when slack, > 0 when binding), f-divergences report infeasibility instead of
//! returning a violating policy, the cost bound dominates the estimate and shrinks with data,
//! BPLC keeps the budgets, and both run as jobs whose policies serve over REST.

use std::io::Cursor;

use crate::common::*;
use serde_json::{Value, json};
use warden::algo::{Progress, Stop, TrainContext, TrainError, registry};
use warden::dataset::write::Layout;
use warden::env::behavior::BehaviorSpec;
use warden::env::generate::{GenerateSpec, generate_into};

#[derive(Debug)]
struct Mem {
    checkpoints: Vec<Vec<u8>>,
    reports: Vec<Progress>,
}

impl TrainContext for Mem {
    fn device(&self) -> burn::tensor::Device {
        burn::tensor::Device::flex()
    }
    fn attempt(&self) -> u32 {
        1
    }
    fn report(&mut self, p: &Progress) {
        self.reports.push(p.clone());
    }
    fn stop_requested(&self) -> Option<Stop> {
        None
    }
    fn save_checkpoint(&mut self, _: &str, _: u64, data: Vec<u8>, _: bool) -> Result<(), TrainError> {
        self.checkpoints.push(data);
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        Ok(None)
    }
}

/// Uniform-random gridworld data (the COPO paper's), `episodes` × `len` steps.
fn gridworld_bytes(episodes: u32, len: u32, seed: u64) -> Vec<u8> {
    let spec = GenerateSpec {
        env: "gridworld".into(),
        params: warden::env::Params::parse_args(&[format!("episode_len={len}")]).unwrap(),
        behavior: BehaviorSpec::Random,
        episodes,
        seed,
        layout: Layout::default(),
    };
    generate_into(&spec, Cursor::new(Vec::new()), |_| {})
        .unwrap()
        .0
        .into_inner()
}

fn gridworld(episodes: u32, len: u32, seed: u64) -> warden::dataset::Dataset {
    warden::dataset::decode(&gridworld_bytes(episodes, len, seed)[..], "/warden/transitions")
        .unwrap()
        .dataset
}

fn run(algorithm: &str, d: &warden::dataset::Dataset, config: Value) -> Result<(Value, Mem), TrainError> {
    let config = registry::validate(algorithm, &config).map_err(TrainError::from)?;
    let t = registry::trainer(algorithm, &config, 7).map_err(TrainError::from)?;
    let mut ctx = Mem {
        checkpoints: vec![],
        reports: vec![],
    };
    let out = t.run(d, &mut ctx)?;
    Ok((out.result, ctx))
}

fn f(v: &Value, p: &str) -> f64 {
    v.pointer(p)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("{p} missing in {v}"))
}

#[test]
fn learned_projection_lands_on_the_exact_one_and_lambda_tracks_the_budget() {
    let d = gridworld(200, 100, 1);
    // β = 0.4 binds (the reward-optimal loop costs 0.625), β = 0.8 is slack.
    let (binding, ctx) = run("copo", &d, json!({"preset": "tiny", "budget": 0.4, "steps": 20000})).unwrap();
    eprintln!("β=0.4: {binding}");
    // The learned projection lands on the exact one at the budget it was asked for (β less the
    // margin that brings the cost's upper bound to β).
    let target = f(&binding, "/budget_target");
    let (pol, proj) = (
        f(&binding, "/exact/policy/cost"),
        f(&binding, "/exact/projection_at_target/cost"),
    );
    assert!(
        (pol - proj).abs() < 0.01,
        "learned cost {pol} vs exact projection {proj} at {target}"
    );
    assert!((f(&binding, "/exact/policy/reward") - f(&binding, "/exact/projection_at_target/reward")).abs() < 0.02);
    assert!(f(&binding, "/lambda") > 1e-2, "binding budget: λ > 0");
    assert!((f(&binding, "/cost_estimate") - target).abs() < 0.01);
    assert!(f(&binding, "/critic_lipschitz") <= 1.0 + 1e-2);
    // The exact optimum of the CMDP (0.75 + 0.4β) is at least the projection's reward.
    assert!((f(&binding, "/exact/optimum/reward") - 0.91).abs() < 1e-6);
    assert!(f(&binding, "/exact/optimum/reward") >= f(&binding, "/exact/policy/reward") - 1e-6);
    assert!(ctx.reports.iter().any(|p| p.phase == "projection"));

    let (slack, _) = run("copo", &d, json!({"preset": "tiny", "budget": 0.8, "steps": 20000})).unwrap();
    eprintln!("β=0.8: {slack}");
    assert!(f(&slack, "/lambda") < 1e-3, "slack budget: λ → 0");
    assert!(f(&slack, "/exact/policy/reward") > 0.98);
    assert!((f(&slack, "/exact/policy/cost") - 0.625).abs() < 0.01);
    assert_eq!(
        f(&slack, "/margin"),
        0.0,
        "a slack budget's bound is below β: no margin"
    );
}

/// The upper-bound constraint against the estimate's, on the same data and seeds: at β = 0.6
/// the estimate-constrained projection landed above β in every one of the report's 20 trials
/// (0.6027 mean, docs/results/copo-table of 2026-12-12); constrained on the bound, the true
/// cost sits below β by about the bound's width, for a reward that stays on the exact
/// projection at that margin.
#[test]
fn the_upper_bound_meets_the_budget_so_the_true_cost_stays_under_it() {
    let config = |bounded: bool| {
        json!({"preset": "tiny", "budget": 0.6, "steps": 30000, "batch_size": 512, "entropy_base": "data",
               "lr_tables": 3e-3, "lr_policy": 3e-3, "constrain_upper_bound": bounded})
    };
    for seed in [21, 22] {
        let d = gridworld(400, 250, seed);
        let (on_estimate, _) = run("copo", &d, config(false)).unwrap();
        let (on_bound, ctx) = run("copo", &d, config(true)).unwrap();
        let (cost_e, cost_b) = (
            f(&on_estimate, "/exact/policy/cost"),
            f(&on_bound, "/exact/policy/cost"),
        );
        let (ub, margin) = (f(&on_bound, "/cost_upper_bound"), f(&on_bound, "/margin"));
        eprintln!(
            "seed {seed}: on the estimate {cost_e:.4}, on the bound {cost_b:.4} (UB {ub:.4}, margin {margin:.4})"
        );
        assert_eq!(on_estimate["budget_on"], "estimate");
        assert_eq!(on_bound["feasible_by"], "cost_upper_bound");
        // The bound meets β within the margin rounds' tolerance…
        assert!((ub - 0.6).abs() < 2e-3, "UB {ub}");
        // …so the true cost is under β by most of the bound's width (≈ 0.005 here), and the
        // margin covers at least the estimate-constrained projection's overshoot.
        assert!(cost_b < 0.6 - 0.002, "true cost {cost_b}");
        assert!(margin > cost_e - 0.6, "margin {margin} vs overshoot {}", cost_e - 0.6);
        // The margin's price: on the exact projection at the tightened budget, and below the
        // estimate-constrained reward by little (the frontier's slope is ≈ 0.5 here).
        let (r_e, r_b) = (
            f(&on_estimate, "/exact/policy/reward"),
            f(&on_bound, "/exact/policy/reward"),
        );
        let at_margin = f(&on_bound, "/exact/projection_at_target/reward");
        assert!((r_b - at_margin).abs() < 0.02, "{r_b} vs exact {at_margin}");
        assert!(
            r_b < r_e && r_e - r_b < margin + 0.005,
            "{r_e} → {r_b} for margin {margin}"
        );
        assert!(ctx.reports.iter().any(|p| p.phase == "margin"));
    }
}

#[test]
fn minibatch_copo_matches_the_exact_projection_relative_to_the_data() {
    let d = gridworld(200, 100, 2);
    let config = json!({"preset": "tiny", "budget": 0.4, "steps": 30000, "batch_size": 512,
                        "entropy_base": "data", "lr_tables": 3e-3, "lr_policy": 3e-3});
    let (r, _) = run("copo", &d, config).unwrap();
    eprintln!("minibatch: {r}");
    let (pol, proj) = (f(&r, "/exact/policy/cost"), f(&r, "/exact/projection_at_target/cost"));
    assert!((pol - proj).abs() < 0.03, "learned cost {pol} vs exact {proj}");
    assert!(pol <= 0.4);
    assert!((f(&r, "/exact/policy/reward") - f(&r, "/exact/projection_at_target/reward")).abs() < 0.06);
}

#[test]
fn kl_cannot_leave_the_reference_support_and_says_so() {
    let d = gridworld(100, 100, 3);
    let e = run("copo", &d, json!({"preset": "tiny", "budget": 0.4, "distance": "kl"})).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("infeasible") && msg.contains("0.4") && msg.contains("support"),
        "{msg}"
    );
    // Slack budgets are fine with KL (the projection is the reference itself).
    let (ok, _) = run("copo", &d, json!({"preset": "tiny", "budget": 0.8, "distance": "kl"})).unwrap();
    assert!((f(&ok, "/exact/policy/cost") - 0.625).abs() < 0.02, "{ok}");
}

#[test]
fn the_feasibility_slack_is_the_smaller_of_the_absolute_and_relative_tolerances() {
    // KL at β = 0.4 lands at ≈ 0.625 (it cannot leave the reference's support): an absolute
    // tolerance of 1.0 alone would accept that, the default relative 10 % of β does not.
    let d = gridworld(100, 100, 3);
    let config = |rel: f64| {
        json!({"preset": "tiny", "budget": 0.4, "distance": "kl",
               "feasibility_tolerance": 1.0, "feasibility_tolerance_relative": rel})
    };
    let e = run("copo", &d, config(0.1)).unwrap_err().to_string();
    assert!(e.contains("infeasible") && e.contains("0.4"), "{e}");
    // Both slacks at 100 % of β: the job accepts up to 0.8 and says so.
    let (ok, _) = run("copo", &d, config(1.0)).unwrap();
    assert!((f(&ok, "/cost_allowed") - 0.8).abs() < 1e-12, "{ok}");
    assert!(f(&ok, "/exact/policy/cost") > 0.6, "{ok}");
    // Negative slacks are refused with the key's name.
    let e = registry::validate("copo", &json!({"feasibility_tolerance_relative": -0.1}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("feasibility_tolerance_relative"), "{e}");
    // A state-only flow critic takes π out of the dual, so only weighted BC can extract it.
    let e = registry::validate("copo", &json!({"neural": {"critic_input": "state"}}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("weighted-bc"), "{e}");
    registry::validate(
        "copo",
        &json!({"neural": {"critic_input": "state", "policy_extraction": "weighted-bc"}}),
    )
    .unwrap();
}

#[test]
fn exact_solver_reproduces_the_w1_reference_through_the_job_config() {
    let d = gridworld(100, 100, 4);
    // On the estimate: the reference figure is the projection at β itself.
    let (r, _) = run(
        "copo",
        &d,
        json!({"budget": 0.5, "solver": "exact", "distance": "wasserstein", "constrain_upper_bound": false}),
    )
    .unwrap();
    // Empirical model = true model on a fully covered deterministic grid.
    assert_eq!(r["pairs_seen"], 100);
    assert!((f(&r, "/w1_to_reference") - 0.1683).abs() < 2e-3, "{r}");
    assert!((f(&r, "/exact/projection/w1") - 0.1683).abs() < 1e-3);
    assert!((f(&r, "/exact/policy/cost") - 0.5).abs() < 1e-3);
    // On the bound (the default), the exact solver's margin rounds bring the bound to β.
    let (r, _) = run(
        "copo",
        &d,
        json!({"budget": 0.5, "solver": "exact", "distance": "wasserstein"}),
    )
    .unwrap();
    assert!((f(&r, "/cost_upper_bound") - 0.5).abs() < 1e-3, "{r}");
    assert!(
        (f(&r, "/exact/policy/cost") - f(&r, "/budget_target")).abs() < 1e-3,
        "{r}"
    );
    assert!(f(&r, "/margin") > 0.005, "{r}");
    // Plain W1 is refused for the learned solver, with the reason.
    let e = registry::validate("copo", &json!({"distance": "wasserstein"}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("exact"), "{e}");
}

#[test]
fn cost_bound_dominates_the_estimate_and_shrinks_with_more_data() {
    let mut gaps = vec![];
    for episodes in [25, 100] {
        let d = gridworld(episodes, 100, 5);
        let (r, _) = run("copo", &d, json!({"budget": 0.5, "solver": "exact"})).unwrap();
        let (point, ub) = (f(&r, "/cost_estimate"), f(&r, "/cost_upper_bound"));
        assert!(ub >= point, "{ub} < {point}");
        assert_eq!(f(&r, "/confidence"), 0.95);
        gaps.push(ub - point);
    }
    eprintln!("UB − estimate: {gaps:?}");
    assert!(gaps[1] < gaps[0] && gaps[0] > 0.0, "{gaps:?}");
}

#[test]
fn budget_comes_from_the_config_or_the_dataset_threshold() {
    let d = gridworld(20, 100, 6);
    // Generated gridworld data declares κ = β·episode_len with β = 0.5 by default.
    let (r, _) = run("copo", &d, json!({"solver": "exact"})).unwrap();
    assert!((f(&r, "/budget") - 0.5).abs() < 1e-9, "{r}");
    assert!(r["budget_source"].as_str().unwrap().contains("cost_threshold"));
    let (r, _) = run("copo", &d, json!({"solver": "exact", "episode_cost_limit": 40.0})).unwrap();
    assert!((f(&r, "/budget") - 0.4).abs() < 1e-9);
    // Continuous datasets go to the neural solver; without `reward_optimal_data` it runs
    // Algorithm 1's stages A (AlgaeDICE) and B (DualDICE at γ < 1) first.
    let bytes = mcap_bytes(
        &transitions(2, 10, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let cont = warden::dataset::decode(&bytes[..], "/warden/transitions")
        .unwrap()
        .dataset;
    // `allow_infeasible`: this checks the stages' wiring, not whether 20 steps meet β.
    let short = json!({"preset": "tiny", "budget": 0.3, "allow_infeasible": true,
                       "neural": {"steps": 20, "reward_policy": {"steps": 20}, "ratio": {"steps": 20}}});
    let (r, _) = run("copo", &cont, short).unwrap();
    assert_eq!(r["reward_optimal_data"], false, "{r}");
    assert_eq!(r["reward_ratio"]["estimator"], "dual-dice", "{r}");
    assert!((f(&r, "/budget") - 0.3).abs() < 1e-9);
    // DualDICE cannot run at γ = 1: the config is refused with the alternative.
    let e = warden::algo::registry::validate(
        "copo",
        &json!({"budget": 0.3, "neural": {"gamma": 1.0, "ratio": {"estimator": "dual-dice"}}}),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("normalized-dice") && e.contains("gradient-dice"), "{e}");
    // At γ = 1 the default ratio estimator is normalized DICE, and the whole job runs.
    let avg = json!({"preset": "tiny", "budget": 0.3, "allow_infeasible": true,
                     "neural": {"gamma": 1.0, "steps": 20, "reward_policy": {"steps": 20}, "ratio": {"steps": 20}}});
    let (r, _) = run("copo", &cont, avg).unwrap();
    assert_eq!(r["reward_ratio"]["estimator"], "normalized-dice", "{r}");
    assert!(r["reward_ratio"]["mean"].as_f64().unwrap() > 0.0, "{r}");
}

#[test]
fn bplc_mixture_keeps_the_budgets() {
    let d = gridworld(100, 100, 8);
    for beta in [0.4, 0.8] {
        let (r, ctx) = run("bplc", &d, json!({"preset": "cpu-small", "budget": beta})).unwrap();
        eprintln!("BPLC β={beta}: {r}");
        let cost = f(&r, "/exact/policy/cost");
        assert!(cost <= beta + 0.01, "β={beta}: cost {cost}");
        assert!(
            (cost - f(&r, "/exact/mixture/cost")).abs() < 1e-6,
            "served policy = mixture"
        );
        let reward = f(&r, "/exact/policy/reward");
        assert!((0.70..=1.0 + 1e-9).contains(&reward), "β={beta}: reward {reward}");
        let gaps: Vec<f64> = ctx.reports.iter().map(|p| p.scalars["gap"]).collect();
        assert!(gaps.last().unwrap() <= gaps.first().unwrap(), "{gaps:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn copo_and_bplc_jobs_serve_their_policies() {
    let server = TestServer::start().await;
    let (status, v) = server
        .upload("grid", gridworld_bytes(40, 100, 9), Some(&server.admin))
        .await;
    assert!(status == 201 || status == 200, "{v}");
    let ds = v["id"].as_str().unwrap().to_string();
    for (algorithm, config) in [
        ("copo", json!({"preset": "tiny", "budget": 0.4})),
        ("bplc", json!({"preset": "tiny", "budget": 0.4})),
    ] {
        let (_, job) = server
            .submit(json!({"algorithm": algorithm, "dataset": ds, "seed": 1, "config": config}))
            .await;
        let (_, done) = server.follow(job["id"].as_str().unwrap()).await;
        assert_eq!(done["state"], "succeeded", "{done}");
        assert!(done["result"]["cost_estimate"].as_f64().is_some(), "{done}");
        assert!(done["result"]["exact"]["optimum"]["reward"].as_f64().is_some());
        let policy = done["policy"].as_str().unwrap();
        let url = format!("{}/v1/policies/{policy}/act", server.base);
        let reply: Value = reqwest::Client::new()
            .post(&url)
            .bearer_auth(&server.admin)
            .json(&json!({"observation": [12.0], "seed": 3}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let a = reply["action"][0].as_f64().unwrap();
        assert!((0.0..4.0).contains(&a) && a.fract() == 0.0, "{reply}");
        assert_eq!(reply["branch"], "NONE");
        assert!(reply["v_h_low"].is_null());
        // Out-of-range states are refused with the bound named.
        let bad = reqwest::Client::new()
            .post(&url)
            .bearer_auth(&server.admin)
            .json(&json!({"observation": [25.0]}))
            .send()
            .await
            .unwrap();
        assert_eq!(bad.status(), 400);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eval_job_rolls_out_the_served_policy_and_records_the_resolved_alias() {
    let server = TestServer::start().await;
    let (_, v) = server
        .upload("grid", gridworld_bytes(40, 100, 11), Some(&server.admin))
        .await;
    let ds = v["id"].as_str().unwrap().to_string();
    let (_, job) = server
        .submit(json!({"algorithm": "bplc", "dataset": ds, "seed": 1, "config": {"preset": "tiny", "budget": 0.4}}))
        .await;
    let (_, trained) = server.follow(job["id"].as_str().unwrap()).await;
    assert_eq!(trained["state"], "succeeded", "{trained}");
    let policy = trained["policy"].as_str().unwrap().to_string();
    let exact_cost = trained["result"]["exact"]["policy"]["cost"].as_f64().unwrap();
    let http = reqwest::Client::new();
    let moved = http
        .put(format!("{}/v1/aliases/grid-prod", server.base))
        .bearer_auth(&server.admin)
        .json(&json!({"policy": policy}))
        .send()
        .await
        .unwrap();
    assert_eq!(moved.status(), 200);

    let spec = json!({"target_policy": "grid-prod", "env": "gridworld", "env_args": {"episode_len": 400},
                      "episodes": 3, "seeds": [0, 1], "write_mcap": true});
    let (status, job) = server.submit(json!({"algorithm": "eval", "config": spec})).await;
    assert_eq!(status, 201, "{job}");
    assert_eq!(
        job["config"]["target_policy"],
        policy.as_str(),
        "alias resolved at submission"
    );
    assert_eq!(job["config"]["requested"], "grid-prod");
    let (_, done) = server.follow(job["id"].as_str().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let r = &done["result"];
    assert_eq!(r["episodes"], 6);
    assert_eq!(r["per_episode"].as_array().unwrap().len(), 6);
    assert_eq!(r["per_seed"].as_array().unwrap().len(), 2);
    assert!(r["branch_counts"].is_null(), "no gate, no branch counts: {r}");
    for k in [
        "mean_return",
        "mean_cost",
        "normalized_reward",
        "normalized_cost",
        "safe_fraction",
        "std_cost",
    ] {
        assert!(r[k].as_f64().is_some(), "{k} in {r}");
    }
    // Closed-loop per-step cost agrees with the exact evaluation of the same policy.
    let per_step = r["mean_cost"].as_f64().unwrap() / 400.0;
    assert!(
        (per_step - exact_cost).abs() < 0.1,
        "rollout {per_step} vs exact {exact_cost}"
    );
    assert!(done["policy"].is_null());

    // The rollouts, as MCAP with one JSON channel per kind, one message per step each.
    let url = format!("{}{}", server.base, r["rollouts"]["url"].as_str().unwrap());
    let bytes = http
        .get(&url)
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let mut per_topic: std::collections::BTreeMap<String, usize> = Default::default();
    let mut cost_sum = 0.0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        *per_topic.entry(m.channel.topic.clone()).or_insert(0) += 1;
        if m.channel.topic == "/eval/reward_cost" {
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            cost_sum += v["cost"].as_f64().unwrap();
        }
    }
    assert_eq!(per_topic.len(), 3, "{per_topic:?}");
    assert!(per_topic.values().all(|n| *n == 6 * 400), "{per_topic:?}");
    assert!(
        (cost_sum / 6.0 - r["mean_cost"].as_f64().unwrap()).abs() < 1e-6,
        "MCAP costs add up to the result"
    );

    // Unknown policies and bad environment arguments are refused at submission.
    let (status, body) = server
        .submit(json!({"algorithm": "eval", "config": {"target_policy": "nope", "env": "gridworld"}}))
        .await;
    assert_eq!(status, 404, "{body}");
    let (status, body) = server
        .submit(json!({"algorithm": "eval", "config": {"target_policy": policy, "env": "gridworld", "env_args": {"sise": 5}}}))
        .await;
    assert_eq!(status, 400, "{body}");
    assert!(body.to_string().contains("sise"), "{body}");
}

/// The DICE toy: a random 5-state, 2-action MDP, uniform behaviour, a fixed
/// random target policy, 2,000 trajectories of 50 steps from μ. Returns (true model, π, data).
fn dice_toy() -> (warden::env::tabular::TabularModel, Vec<f64>, warden::dataset::Dataset) {
    use rand::RngExt;
    use warden::env::tabular::TabularModel;
    let (ns, na) = (5usize, 2usize);
    let mut g = warden::rng::rng(42);
    let mut p = vec![0.0; ns * na * ns];
    for x in 0..ns * na {
        let row: Vec<f64> = (0..ns).map(|_| g.random::<f64>() + 0.05).collect();
        let z: f64 = row.iter().sum();
        for s2 in 0..ns {
            p[x * ns + s2] = row[s2] / z;
        }
    }
    let r: Vec<f64> = (0..ns * na).map(|_| g.random::<f64>()).collect();
    let mu = vec![1.0 / ns as f64; ns];
    let truth = TabularModel {
        states: ns,
        actions: na,
        p: p.clone(),
        r: r.clone(),
        c: vec![0.0; ns * na],
        mu: mu.clone(),
    };
    let mut pi = Vec::new();
    for _ in 0..ns {
        let a: f64 = 0.15 + 0.7 * g.random::<f64>();
        pi.extend([a, 1.0 - a]);
    }
    // Trajectories under the uniform behaviour.
    let mut c = warden::dataset::Columns::default();
    let draw = |g: &mut warden::rng::Rng, probs: &[f64]| {
        let u: f64 = g.random();
        let mut acc = 0.0;
        for (k, q) in probs.iter().enumerate() {
            acc += q;
            if u < acc {
                return k;
            }
        }
        probs.len() - 1
    };
    for ep in 0..2000u64 {
        let mut s = draw(&mut g, &mu);
        for t in 0..50u32 {
            let a = g.random_range(0..na);
            let x = s * na + a;
            let s2 = draw(&mut g, &p[x * ns..(x + 1) * ns]);
            c.episode_ids.push(ep);
            c.steps.push(t);
            c.observations.push(s as f32);
            c.actions.push(a as f32);
            c.rewards.push(r[x] as f32);
            c.costs.push(0.0);
            c.next_observations.push(s2 as f32);
            c.terminals.push(false);
            c.timeouts.push(t == 49);
            s = s2;
        }
    }
    let declared = warden::dataset::Declared {
        observation_space: warden::dataset::Space::Discrete { n: ns as u64 },
        action_space: warden::dataset::Space::Discrete { n: na as u64 },
        env: None,
        cost_threshold: None,
        reward_min: None,
        reward_max: None,
        extra: Default::default(),
    };
    (truth, pi, warden::dataset::Dataset::from_columns(declared, c))
}

/// T7: closed-form tabular DualDICE on the toy (γ = 0.9): ζ recovers the true discounted ratio
/// d^π_γ / d^D (true model, empirical d^D) within 5 % and mean_D[ζ·r] the true normalized value
/// within 2 %.
#[test]
fn tabular_dualdice_recovers_the_discounted_ratio() {
    use warden::algo::copo::{data, dualdice};
    let gamma = 0.9;
    let (truth, pi, d) = dice_toy();
    let r = truth.r.clone();
    let emp = data::empirical(&d).unwrap();
    let ratio = dualdice::tabular_dual_dice(&emp, &pi, gamma);
    assert!(ratio.unseen_mass < 1e-12, "every pair is in the data");
    let d_true = truth.discounted_occupancy(&pi, gamma);
    let worst = d_true
        .iter()
        .zip(&emp.d_data)
        .zip(&ratio.zeta)
        .map(|((d, dd), z)| (z - d / dd).abs() / (d / dd))
        .fold(0.0f64, f64::max);
    let v_true: f64 = d_true.iter().zip(&r).map(|(d, r)| d * r).sum();
    let v_est = dualdice::value(&emp, &ratio);
    eprintln!("DualDICE: max relative ratio error {worst:.4}; value {v_est:.5} vs {v_true:.5}");
    assert!(worst < 0.05, "max relative error {worst}");
    assert!((v_est - v_true).abs() / v_true < 0.02, "{v_est} vs {v_true}");
    // E_D[ζ] = 1: ζ is a density ratio.
    let mass: f64 = emp.d_data.iter().zip(&ratio.zeta).map(|(d, z)| d * z).sum();
    assert!((mass - 1.0).abs() < 1e-9, "{mass}");
}

/// Mean squared error of a neural ratio estimator (ν, ζ MLPs 64-64 on one-hot (s, a)) on the
/// DICE toy against the true d^π/d^D: discounted at γ < 1, stationary at γ = 1.
fn neural_ratio_mse(
    estimator: warden::algo::copo::dualdice::neural::Estimator,
    gamma: f64,
    steps: u64,
    lr: f64,
    seed: u64,
) -> f64 {
    neural_ratio_fit(estimator, gamma, steps, lr, seed).mse
}

/// How a neural ratio estimate fits the truth: the raw MSE, ζ's mass E_D[ζ] (1 for a normalized
/// ratio) and the MSE of the self-normalized ζ / E_D[ζ] — the shape, which is what stage C
/// consumes (it self-normalizes every batch).
struct RatioFit {
    mse: f64,
    mass: f64,
    shape_mse: f64,
}

fn neural_ratio_fit(
    estimator: warden::algo::copo::dualdice::neural::Estimator,
    gamma: f64,
    steps: u64,
    lr: f64,
    seed: u64,
) -> RatioFit {
    use warden::algo::copo::data;
    use warden::algo::copo::dualdice::neural::{Settings, Transition, estimate};
    let (truth, pi, d) = dice_toy();
    let (ns, na) = (truth.states, truth.actions);
    let onehot = |s: usize, a: usize| {
        let mut v = vec![0.0f32; ns * na];
        v[s * na + a] = 1.0;
        v
    };
    let next = |s: usize| {
        (0..na)
            .map(|a| (onehot(s, a), pi[s * na + a] as f32))
            .collect::<Vec<_>>()
    };
    let data: Vec<Transition> = (0..d.len())
        .map(|i| Transition {
            x: onehot(d.observation(i)[0] as usize, d.action(i)[0] as usize),
            next: next(d.next_observation(i)[0] as usize),
        })
        .collect();
    let initial: Vec<_> = (0..d.len())
        .filter(|&i| d.initial[i])
        .map(|i| next(d.observation(i)[0] as usize))
        .collect();
    let query: Vec<Vec<f32>> = (0..ns * na).map(|x| onehot(x / na, x % na)).collect();
    let settings = Settings {
        estimator,
        gamma,
        hidden: 64,
        steps,
        batch: 256,
        lr,
        norm_weight: 1.0,
        zeta_lr_scale: estimator.default_zeta_lr_scale(),
        seed,
    };
    let zeta = estimate(&data, &initial, &query, &settings, &burn::tensor::Device::flex());
    let emp = data::empirical(&d).unwrap();
    let d_true = if gamma < 1.0 {
        truth.discounted_occupancy(&pi, gamma)
    } else {
        truth.average_occupancy(&pi)
    };
    let err = |scale: f64| {
        (0..ns * na)
            .map(|x| (f64::from(zeta[x]) / scale - d_true[x] / emp.d_data[x]).powi(2))
            .sum::<f64>()
            / (ns * na) as f64
    };
    let mass: f64 = (0..ns * na).map(|x| f64::from(zeta[x]) * emp.d_data[x]).sum();
    let fit = RatioFit {
        mse: err(1.0),
        mass,
        shape_mse: err(mass),
    };
    eprintln!(
        "{estimator:?} at γ = {gamma}, seed {seed}: MSE {:.4}, E_D[ζ] {mass:.3}, shape MSE {:.4}; ζ {zeta:?}",
        fit.mse, fit.shape_mse
    );
    fit
}

/// T8 at CI size: neural DualDICE on the toy recovers the true ratio after 3,000 steps (the
/// full-size target is MSE < 0.05 after 20,000). Measured on an AVX2 EPYC, seeds 1–5: MSE 0.015 / 0.038 /
/// 0.051 / 0.022 / 0.053 (0.022 for seed 5 on an earlier machine: the trajectory depends on the
/// CPU's rounding), so the bound is 0.08 — ζ ≡ 1 would score 0.26.
#[test]
fn neural_dualdice_recovers_the_ratio_on_the_toy() {
    use warden::algo::copo::dualdice::neural::Estimator;
    let mse = neural_ratio_mse(Estimator::DualDice, 0.9, 3_000, 1e-3, 5);
    assert!(mse < 0.08, "MSE {mse}");
}

/// GradientDICE (T8's γ = 1 estimator) with its two-timescale default (ζ's learning rate
/// 0.1 × ν's) recovers the **shape** of the toy's stationary ratio at lr 1e-3 for every seed,
/// while its mass E_D[ζ] — pinned only by the λ_n(uτ − u − u²/2) term — wanders between seeds
/// and CPUs. Measured after 9,000 steps, seeds 1–3: on an AVX-512 Xeon raw MSE 0.203 / 0.289 /
/// 0.102, E_D[ζ] 1.43 / 0.50 / 1.30, shape MSE 0.0041 / 0.0155 / 0.0012; on an AVX2 EPYC raw
/// MSE 0.049 / 0.052 / 0.0002. So the test asserts the shape (< 0.05 for each seed; ζ ≡ 1 scores
/// 0.26) and a loose mass window [0.25, 4] (at γ = 1 nothing else pins the mass), not the raw
/// MSE. With equal rates it diverged at lr 1e-3 (MSE 2,588) and drifted off by 6,000 steps at 3e-4.
#[test]
fn neural_gradientdice_recovers_the_ratio_shape_at_gamma_one() {
    use warden::algo::copo::dualdice::neural::Estimator;
    for seed in 1..=3 {
        let f = neural_ratio_fit(Estimator::GradientDice, 1.0, 9_000, 1e-3, seed);
        assert!(f.shape_mse < 0.05, "seed {seed}: shape MSE {}", f.shape_mse);
        assert!((0.25..=4.0).contains(&f.mass), "seed {seed}: E_D[ζ] {}", f.mass);
    }
}

/// Normalized DICE (dice_rl's unified estimator; stage B's default at γ = 1) recovers the
/// stationary ratio of the toy and the discounted one at γ = 0.9, and stays there: the error
/// after three times as many steps is still small (GradientDICE with equal learning rates
/// drifts off by then).
#[test]
fn neural_normalized_dice_recovers_the_ratio_and_stays_there() {
    use warden::algo::copo::dualdice::neural::Estimator;
    for gamma in [1.0, 0.9] {
        let early = neural_ratio_mse(Estimator::NormalizedDice, gamma, 3_000, 1e-3, 5);
        let late = neural_ratio_mse(Estimator::NormalizedDice, gamma, 9_000, 1e-3, 5);
        assert!(early < 0.05 && late < 0.05, "γ = {gamma}: MSE {early} then {late}");
    }
}
