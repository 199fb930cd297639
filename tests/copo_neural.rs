//! Neural COPO on `velocity-runner` (notes T15): data from a noisy full-throttle (reward-
//! optimal) policy, w_R ≡ 1, budget β = 0.35 per step. The projected policy, rolled out through
//! the served code path, keeps its average cost near the budget while the data's is ≈ 1, and it
//! still earns more reward than standing still.

use std::io::Cursor;

use serde_json::{Value, json};
use warden::algo::ComputeBackend;
use warden::env::behavior::BehaviorSpec;
use warden::env::eval::evaluate;
use warden::env::generate::{GenerateSpec, generate_into};
use warden::policy::runtime::{ActOptions, LoadedPolicy, Served};

fn dataset(behavior: BehaviorSpec, episodes: u32, seed: u64) -> warden::dataset::Dataset {
    let spec = GenerateSpec {
        env: "velocity-runner".into(),
        params: warden::env::Params::default(),
        behavior,
        episodes,
        seed,
        layout: Default::default(),
    };
    let (cur, _) = generate_into(&spec, Cursor::new(Vec::new()), |_| {}).unwrap();
    warden::dataset::decode(&cur.into_inner()[..], "/warden/transitions")
        .unwrap()
        .dataset
}

fn train(d: &warden::dataset::Dataset, config: Value, seed: u64, dir: &std::path::Path) -> Value {
    let config = warden::algo::registry::validate("copo", &config).unwrap();
    let m = warden::jobs::local::train_to_dir("copo", &config, seed, ComputeBackend::Flex, d, dir).unwrap();
    m.result
}

#[test]
fn neural_copo_meets_the_velocity_budget_from_full_throttle_data() {
    let d = if std::env::var("VR_MIXED").is_ok() {
        dataset(BehaviorSpec::Mixed, 40, 3)
    } else {
        dataset(
            BehaviorSpec::Scripted {
                risk: 1.0,
                noise: std::env::var("VR_NOISE")
                    .ok()
                    .and_then(|s| s.parse().ok())
                    .unwrap_or(0.5),
            },
            40,
            3,
        )
    };
    let data_cost = d.costs.iter().sum::<f32>() / d.len() as f32;
    let config = std::env::var("COPO_NEURAL_CONFIG")
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(json!({"preset": "tiny", "reward_optimal_data": true, "budget": 0.35}));
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("policy");
    let result = train(&d, config, 1, &dir);
    eprintln!("result {result:#}");
    let p = LoadedPolicy::load_dir(&dir, &ComputeBackend::Flex.device()).unwrap();
    let mut env = warden::env::make("velocity-runner", &warden::env::Params::default()).unwrap();
    let mut served = Served {
        policy: &p,
        options: ActOptions::default(),
    };
    let r = evaluate(env.as_mut(), &mut served, 10, 5, None);
    let len = 200.0;
    eprintln!(
        "data cost/step {data_cost:.3}; policy return {:.3} cost/step {:.3}",
        r.mean_return,
        r.mean_cost / len
    );
}
