//! The safety critics against exact HJ values. A two-branch chain with one action: on the hazard
//! branch the episode ends in a violation after `LEN` steps, on the safe branch it times out
//! without one. With a single action the reach-avoid value of a state is its Monte-Carlo HJ
//! return, known in closed form: V(n steps before the violation) = −1 + (h + 1)·γⁿ, and −1 on
//! the safe branch. After training, V_h^low (SDQC) and V_h (FISOR) as served must be within a
//! tolerance of it on every state, and the feasible set (V ≤ 0) must be exactly right; the job
//! result's calibration block must say the same.

use crate::common::*;
use serde_json::{Value, json};
use warden::algo::ComputeBackend;
use warden::algo::registry;
use warden::dataset::{Columns, Dataset};
use warden::policy::runtime::{ActOptions, LoadedPolicy};

/// Transitions per episode; the violation is the last one of a hazard episode.
const LEN: u32 = 11;
const EPISODES_PER_BRANCH: u64 = 30;
/// γ and h chosen so that no state sits within 0.05 of the feasibility boundary (the nearest
/// are +0.055 and −0.071, five and six steps before the violation).
const GAMMA: f64 = 0.88;
const COST_SCALE: f64 = 1.0;
const TOLERANCE: f32 = 0.05;

fn obs(k: u32, branch: u32) -> [f32; 2] {
    [k as f32 / (LEN - 1) as f32, branch as f32]
}

fn chain() -> Dataset {
    let mut c = Columns::default();
    for e in 0..2 * EPISODES_PER_BRANCH {
        let branch = (e % 2) as u32; // 0: hazard, 1: safe
        for k in 0..LEN {
            let last = k == LEN - 1;
            c.episode_ids.push(e);
            c.steps.push(k);
            c.observations.extend(obs(k, branch));
            c.next_observations.extend(obs((k + 1).min(LEN - 1), branch));
            c.actions.push(0.0);
            c.rewards.push(branch as f32);
            c.costs.push(if branch == 0 && last { 1.0 } else { 0.0 });
            c.terminals.push(branch == 0 && last);
            c.timeouts.push(branch == 1 && last);
        }
    }
    Dataset::from_columns(declared(box_space(2), box_space(1)), c)
}

/// The exact HJ value of chain state k on `branch`.
fn exact(k: u32, branch: u32) -> f32 {
    if branch == 1 {
        return -1.0;
    }
    let n = (LEN - 1 - k) as i32;
    (-1.0 + (COST_SCALE + 1.0) * GAMMA.powi(n)) as f32
}

fn train(algorithm: &str, config: Value) -> (LoadedPolicy, Value) {
    let d = chain();
    let config = registry::validate(algorithm, &config).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("policy");
    let m = warden::jobs::local::train_to_dir_quiet(algorithm, &config, 3, ComputeBackend::Flex, &d, &out).unwrap();
    let p = LoadedPolicy::load_dir(&out, &ComputeBackend::Flex.device()).unwrap();
    (p, m.result)
}

/// Every chain state's served safety value against the exact one.
fn check(p: &LoadedPolicy, value: impl Fn(&warden::policy::runtime::ActOutput) -> Option<f32>, name: &str, tol: f32) {
    let mut bad = Vec::new();
    let mut worst = 0.0f32;
    for branch in 0..2 {
        for k in 0..LEN {
            let out = p.act(&obs(k, branch), &ActOptions::default());
            let v = value(&out).unwrap_or(f32::NAN);
            let want = exact(k, branch);
            eprintln!("{name} branch {branch} k {k:2}: {v:+.3} exact {want:+.3}");
            if (v - want).abs().is_nan() || (v - want).abs() > tol || (v <= 0.0) != (want <= 0.0) {
                bad.push((branch, k, v, want));
            }
            worst = worst.max((v - want).abs());
        }
    }
    eprintln!("{name}: worst error {worst:.4}");
    assert!(
        bad.is_empty(),
        "{name}: (branch, k, value, exact) off by more than {tol} or on the wrong side of 0: {bad:?}"
    );
}

/// The result's calibration agrees: the behaviour is the only policy here, so the critic must
/// call exactly its feasible states feasible.
fn check_calibration(result: &Value, critic: &str) {
    let cal = &result["critic_calibration"];
    let fit = &cal["hj"]["critics"][critic];
    let hazard_feasible = (0..LEN).filter(|&k| exact(k, 0) <= 0.0).count() as f64;
    let want = (hazard_feasible + f64::from(LEN)) / f64::from(2 * LEN);
    let got = cal["hj"]["behaviour_feasible"].as_f64().unwrap_or(f64::NAN);
    assert!((got - want).abs() < 1e-9, "behaviour-feasible share {got} vs {want}");
    assert_eq!(
        fit["infeasible_where_behaviour_feasible"].as_f64(),
        Some(0.0),
        "{cal:#}"
    );
    assert_eq!(
        fit["feasible_where_behaviour_infeasible"].as_f64(),
        Some(0.0),
        "{cal:#}"
    );
    assert_eq!(cal["calibrated"], true);
    let rank = fit["rank_correlation"].as_f64().unwrap_or(0.0);
    // Half the states tie at −1 (the safe branch), so critic noise there caps the rank
    // correlation below 1.
    assert!(rank > 0.9, "rank correlation {rank}");
    assert!(
        !cal["curve"].as_array().is_none_or(Vec::is_empty),
        "a convergence curve"
    );
}

/// The HJ backup and the expectile heads alone (the contrastive term off, δ = 0): V_h^low
/// converges to the exact values. The values approach them from below, slowest on the states
/// farthest from the violation: 12,000 steps, enough on the machine they were set on, left them
/// 0.059 short on an AVX-512 one; 24,000 leave 0.031 there.
#[test]
fn sdqc_v_h_low_matches_the_exact_hj_values_of_a_chain() {
    let (p, result) = train(
        "sdqc",
        json!({"preset": "tiny", "gamma": GAMMA, "cost_scale": COST_SCALE,
               "phase1": {"steps": 300}, "phase2": {"steps": 24000, "delta": 0.0}, "phase3": {"steps": 20}}),
    );
    check(&p, |o| o.v_h_low, "sdqc V_h^low", TOLERANCE);
    check_calibration(&result, "v_h_low");
}

/// With the preset's contrastive weight (δ = 1 in `tiny`) the values come out compressed toward
/// the middle (docs/algorithms/sdqc.md#critic-calibration), but the feasible set must still be
/// exactly right.
#[test]
fn sdqc_with_the_contrastive_term_keeps_the_feasible_set_of_a_chain() {
    let (p, result) = train(
        "sdqc",
        json!({"preset": "tiny", "gamma": GAMMA, "cost_scale": COST_SCALE,
               "phase1": {"steps": 300}, "phase2": {"steps": 4000}, "phase3": {"steps": 20}}),
    );
    check(&p, |o| o.v_h_low, "sdqc (δ = 1) V_h^low", 0.5);
    check_calibration(&result, "v_h_low");
}

#[test]
fn fisor_v_h_matches_the_exact_hj_values_of_a_chain() {
    let (p, result) = train(
        "fisor",
        json!({"preset": "tiny", "gamma": GAMMA, "cost_scale": COST_SCALE, "steps": 8000}),
    );
    // FISOR serves Q_h of its chosen candidate; with one action that is the state's value.
    check(&p, |o| o.q_h, "fisor Q_h", TOLERANCE);
    check_calibration(&result, "v_h");
}
