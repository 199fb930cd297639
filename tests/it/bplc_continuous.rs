//! BPLC on continuous data (the discretized-action version): on `velocity-runner`
//! the fitted game's mixture keeps a binding budget in closed loop while a slack budget leaves
//! λ near 0 and the policy fast; a job resumed from a round's checkpoint ends bitwise where the
//! uninterrupted one does; the served mixture follows one member per episode.

use crate::common::generated;
use serde_json::{Value, json};
use warden::algo::{ComputeBackend, Progress, Stop, TrainContext, TrainError, registry};
use warden::env::behavior::BehaviorSpec;
use warden::env::eval::evaluate;
use warden::policy::runtime::{ActOptions, LoadedPolicy, Served};

fn dataset(behavior: BehaviorSpec, episodes: u32, seed: u64) -> warden::dataset::Dataset {
    generated("velocity-runner", behavior, episodes, seed)
}

/// Noisy full throttle (cost ≈ 1 per step) plus uniform-random episodes for coverage.
fn runner_data() -> warden::dataset::Dataset {
    warden::dataset::Dataset::concat(&[
        dataset(BehaviorSpec::Scripted { risk: 1.0, noise: 0.5 }, 12, 3),
        dataset(BehaviorSpec::Random, 8, 4),
    ])
    .unwrap()
}

fn num(r: &Value, k: &str) -> f64 {
    r.pointer(k)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("{k} missing in {r}"))
}

/// Records checkpoints and offers one to resume from.
struct Mem {
    resume: Option<Vec<u8>>,
    checkpoints: Vec<(u64, Vec<u8>)>,
    reports: Vec<Progress>,
}

impl TrainContext for Mem {
    fn device(&self) -> burn::tensor::Device {
        ComputeBackend::Flex.device()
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
    fn save_checkpoint(&mut self, _: &str, step: u64, data: Vec<u8>, _: bool) -> Result<(), TrainError> {
        self.checkpoints.push((step, data));
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        Ok(self.resume.take())
    }
}

fn run(d: &warden::dataset::Dataset, config: Value, resume: Option<Vec<u8>>) -> (warden::algo::TrainOutcome, Mem) {
    let config = registry::validate("bplc", &config).unwrap();
    let trainer = registry::trainer("bplc", &config, 5).unwrap();
    let mut ctx = Mem {
        resume,
        checkpoints: vec![],
        reports: vec![],
    };
    let out = trainer.run(d, &mut ctx).unwrap();
    (out, ctx)
}

#[test]
fn fitted_bplc_keeps_a_binding_budget_in_closed_loop_and_runs_free_when_slack() {
    let d = runner_data();
    let data_cost = f64::from(d.costs.iter().sum::<f32>()) / d.len() as f64;
    assert!(data_cost > 0.5, "the data must violate the budget: {data_cost}");
    let tmp = tempfile::tempdir().unwrap();
    let mut closed = Vec::new();
    for (name, beta) in [("binding", 0.35), ("slack", 1.0)] {
        let config = registry::validate("bplc", &json!({"preset": "tiny", "budget": beta, "iterations": 8})).unwrap();
        let dir = tmp.path().join(name);
        let m = warden::jobs::local::train_to_dir("bplc", &config, 5, ComputeBackend::Flex, &d, &dir).unwrap();
        let r = m.result;
        eprintln!("β = {beta}: {r:#}");
        assert_eq!(r["solver"], "neural");
        assert_eq!(num(&r, "/actions"), 3.0);
        let p = LoadedPolicy::load_dir(&dir, &ComputeBackend::Flex.device()).unwrap();
        assert!(p.seed_per_episode());
        let mut env = warden::env::make("velocity-runner", &warden::env::Params::default()).unwrap();
        let mut served = Served::new(&p, ActOptions::default());
        let e = evaluate(env.as_mut(), &mut served, 20, 9, None);
        let (cost, ret) = (e.mean_cost / 200.0, e.mean_return);
        eprintln!("β = {beta}: closed loop cost/step {cost:.3}, return {ret:.3}");
        closed.push((num(&r, "/lambda"), num(&r, "/cost_estimate"), cost, ret));
    }
    let (binding, slack) = (closed[0], closed[1]);
    assert!(binding.1 <= 0.35 + 0.05, "mixture estimate {binding:?}");
    assert!(
        binding.2 <= 0.35 + 0.1,
        "closed-loop cost under the binding budget: {binding:?}"
    );
    assert!(binding.3 > 0.5, "the binding mixture still moves: {binding:?}");
    assert!(slack.0 < binding.0, "λ smaller when slack: {slack:?} vs {binding:?}");
    assert!(
        slack.2 > binding.2 + 0.2,
        "slack runs faster and costs more: {slack:?} vs {binding:?}"
    );
    assert!(slack.3 > binding.3, "and earns more: {slack:?} vs {binding:?}");
}

#[test]
fn a_resumed_game_ends_bitwise_where_the_uninterrupted_one_does() {
    let d = runner_data();
    let config = json!({"preset": "tiny", "budget": 0.35, "iterations": 4, "epsilon": 1e-9,
                        "neural": {"fqi_rounds": 4, "fqe_rounds": 4, "steps_per_round": 20}});
    let (full, ctx) = run(&d, config.clone(), None);
    assert_eq!(ctx.checkpoints.len(), 4);
    assert_eq!(ctx.reports.len(), 4);
    // Resume from the end of round 2.
    let (step, bytes) = ctx.checkpoints[1].clone();
    assert_eq!(step, 2);
    let (resumed, ctx2) = run(&d, config, Some(bytes));
    assert_eq!(ctx2.reports.len(), 2, "only rounds 3 and 4 ran");
    assert_eq!(full.result, resumed.result);
    assert_eq!(full.artifact.files, resumed.artifact.files);
    assert_eq!(
        full.artifact
            .files
            .iter()
            .filter(|f| f.0.starts_with("member_"))
            .count(),
        4
    );
}

#[test]
fn bad_keys_and_a_missing_budget_are_refused_with_the_reason() {
    let e = registry::validate(
        "bplc",
        &json!({"preset": "tiny", "budget": 0.3, "neural": {"gamma": 1.0}}),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("neural.gamma"), "{e}");
    let e = registry::validate("bplc", &json!({"preset": "tiny", "neural": {"action_levels": 1}}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("neural.action_levels"), "{e}");
    // No budget key and no dataset threshold: the error names the keys to set.
    let mut d = runner_data();
    d.metadata.cost_threshold = None;
    let config = registry::validate("bplc", &json!({"preset": "tiny", "iterations": 1})).unwrap();
    let mut ctx = Mem {
        resume: None,
        checkpoints: vec![],
        reports: vec![],
    };
    let err = registry::trainer("bplc", &config, 1)
        .unwrap()
        .run(&d, &mut ctx)
        .expect_err("refused")
        .to_string();
    assert!(err.contains("`budget`"), "{err}");
}
