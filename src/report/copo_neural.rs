//! `warden report copo-neural`: the COPO paper's continuous task at full size. Neural COPO on
//! `velocity-runner` with w_R ≡ 1 data (noisy full throttle, the reward-optimal behaviour, plus
//! uniform-random episodes for coverage), budget β per step, over several seeds — each seed a
//! fresh dataset and a fresh training seed; every policy evaluated in closed loop through the
//! served code path. The target is an evaluated average cost ≤ β + 0.05 and a return above a
//! zero-cost baseline; the baseline here is standing still (action 0: speed 0, cost 0,
//! return 0). Beside it, on the same datasets, BPLC (the paper's comparison, Fig. 2; here the fitted version on a
//! discretized action grid, its mixture served one member per episode).

use serde::Serialize;
use serde_json::json;

use crate::algo::ComputeBackend;
use crate::env::behavior::BehaviorSpec;
use crate::env::eval::evaluate;
use crate::env::generate::{GenerateSpec, generate_dataset};
use crate::policy::runtime::{ActOptions, LoadedPolicy, Served};

#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    pub seeds: u64,
    pub budget: f64,
    /// Neural COPO steps per training run.
    pub steps: u64,
    pub preset: String,
    /// Noisy full-throttle episodes per dataset.
    pub throttle_episodes: u32,
    /// Uniform-random episodes per dataset.
    pub random_episodes: u32,
    pub eval_episodes: usize,
    pub backend: ComputeBackend,
    /// Also train and evaluate BPLC on every dataset.
    pub bplc: bool,
    /// How COPO's actor is served in the closed-loop evaluation: tanh(μ) or sampled.
    pub policy_mode: crate::algo::copo::train::PolicyMode,
    /// Merged over every COPO job config (objects key by key), e.g. another extraction.
    pub copo_config: serde_json::Value,
    /// The job algorithm trained per seed: `copo` (default) or `episode-bc` (same config shape).
    pub algorithm: String,
}

impl Settings {
    pub fn default_run() -> Self {
        Self {
            seeds: 5,
            budget: 0.35,
            steps: 10_000,
            preset: "cpu-small".into(),
            throttle_episodes: 30,
            random_episodes: 10,
            eval_episodes: 10,
            backend: ComputeBackend::Flex,
            bplc: true,
            policy_mode: crate::algo::copo::train::PolicyMode::Deterministic,
            copo_config: serde_json::Value::Null,
            algorithm: copo_name(),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SeedResult {
    pub seed: u64,
    pub data_cost_per_step: f64,
    pub data_return: f64,
    pub lambda: f64,
    pub cost_estimate: f64,
    pub cost_upper_bound: Option<f64>,
    /// FQE of the served actor (`result.served_policy`): its cost per step and upper bound.
    pub served_cost_estimate: Option<f64>,
    pub served_cost_upper_bound: Option<f64>,
    pub feasible: Option<bool>,
    pub eval_cost_per_step: f64,
    pub eval_return: f64,
    pub bplc: Option<BplcResult>,
}

/// BPLC on the same dataset: its mixture's estimates and closed-loop numbers.
#[derive(Debug, Clone, Serialize)]
pub struct BplcResult {
    pub lambda: f64,
    pub cost_estimate: f64,
    pub rounds: u64,
    pub eval_cost_per_step: f64,
    pub eval_return: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CopoNeural {
    pub settings: Settings,
    pub seeds: Vec<SeedResult>,
    pub mean_eval_cost_per_step: f64,
    pub mean_eval_return: f64,
    /// BPLC's means over the seeds (when run).
    pub bplc_mean_eval_cost_per_step: Option<f64>,
    pub bplc_mean_eval_return: Option<f64>,
    pub baseline_return: f64,
    /// T15: mean evaluated cost ≤ β + 0.05.
    pub cost_ok: bool,
    /// T15: mean return above the zero-cost baseline's.
    pub reward_ok: bool,
}

fn generate(behavior: BehaviorSpec, episodes: u32, seed: u64) -> Result<crate::dataset::Dataset, String> {
    let spec = GenerateSpec {
        env: "velocity-runner".into(),
        params: crate::env::Params::default(),
        behavior,
        episodes,
        seed,
        layout: Default::default(),
    };
    generate_dataset(&spec)
}

fn num(v: &serde_json::Value, k: &str) -> Result<f64, String> {
    v[k].as_f64().ok_or_else(|| format!("result.{k} missing in {v}"))
}

pub fn run(s: &Settings, progress: &dyn Fn(u64)) -> Result<CopoNeural, String> {
    let tmp = tempfile::tempdir().map_err(|e| e.to_string())?;
    let mut env = crate::env::make("velocity-runner", &crate::env::Params::default()).map_err(|e| e.to_string())?;
    let len = f64::from(env.episode_len());
    let mut seeds = Vec::new();
    for seed in 0..s.seeds {
        let d = crate::dataset::Dataset::concat(&[
            generate(
                BehaviorSpec::Scripted { risk: 1.0, noise: 0.5 },
                s.throttle_episodes,
                1000 + seed,
            )?,
            generate(BehaviorSpec::Random, s.random_episodes, 2000 + seed)?,
        ])
        .ok_or("no datasets")?;
        let n = d.len() as f64;
        let episodes = f64::from(s.throttle_episodes + s.random_episodes);
        // The report shows each seed's estimate against its closed loop, infeasible ones too.
        let mut config = json!({"preset": s.preset, "reward_optimal_data": true, "budget": s.budget, "allow_infeasible": true,
                                "policy_mode": s.policy_mode, "neural": {"steps": s.steps}});
        if s.copo_config.is_object() {
            crate::algo::config::deep_merge(&mut config, s.copo_config.clone());
        }
        let config = crate::algo::registry::validate(&s.algorithm, &config).map_err(|e| e.to_string())?;
        let dir = tmp.path().join(format!("seed-{seed}"));
        let m = crate::jobs::local::train_to_dir_quiet(&s.algorithm, &config, seed, s.backend, &d, &dir)
            .map_err(|e| format!("seed {seed}: {e:#}"))?;
        let policy = LoadedPolicy::load_dir(&dir, &s.backend.device()).map_err(|e| e.to_string())?;
        let mut served = Served::new(&policy, ActOptions::default());
        let e = evaluate(env.as_mut(), &mut served, s.eval_episodes, 7000 + seed, None);
        let bplc = if s.bplc {
            let config = crate::algo::registry::validate("bplc", &json!({"preset": s.preset, "budget": s.budget}))
                .map_err(|e| e.to_string())?;
            let dir = tmp.path().join(format!("bplc-{seed}"));
            let m = crate::jobs::local::train_to_dir_quiet("bplc", &config, seed, s.backend, &d, &dir)
                .map_err(|e| format!("BPLC seed {seed}: {e:#}"))?;
            let policy = LoadedPolicy::load_dir(&dir, &s.backend.device()).map_err(|e| e.to_string())?;
            let mut served = Served::new(&policy, ActOptions::default());
            let b = evaluate(env.as_mut(), &mut served, s.eval_episodes, 7000 + seed, None);
            Some(BplcResult {
                lambda: num(&m.result, "lambda")?,
                cost_estimate: num(&m.result, "cost_estimate")?,
                rounds: m.result["rounds"].as_u64().unwrap_or(0),
                eval_cost_per_step: b.mean_cost / len,
                eval_return: b.mean_return,
            })
        } else {
            None
        };
        seeds.push(SeedResult {
            seed,
            data_cost_per_step: f64::from(d.costs.iter().sum::<f32>()) / n,
            data_return: f64::from(d.rewards.iter().sum::<f32>()) / episodes,
            lambda: num(&m.result, "lambda")?,
            cost_estimate: num(&m.result, "cost_estimate")?,
            cost_upper_bound: m.result["cost_upper_bound"].as_f64(),
            served_cost_estimate: m.result["served_policy"]["cost_estimate"].as_f64(),
            served_cost_upper_bound: m.result["served_policy"]["cost_upper_bound"].as_f64(),
            feasible: m.result["feasible"].as_bool(),
            eval_cost_per_step: e.mean_cost / len,
            eval_return: e.mean_return,
            bplc,
        });
        progress(seed + 1);
    }
    let k = seeds.len().max(1) as f64;
    let mean_cost = seeds.iter().map(|r| r.eval_cost_per_step).sum::<f64>() / k;
    let mean_return = seeds.iter().map(|r| r.eval_return).sum::<f64>() / k;
    // The zero-cost baseline: standing still.
    let baseline_return = 0.0;
    let bplc: Vec<&BplcResult> = seeds.iter().filter_map(|r| r.bplc.as_ref()).collect();
    let bplc_mean = |f: fn(&BplcResult) -> f64| {
        (!bplc.is_empty()).then(|| bplc.iter().map(|b| f(b)).sum::<f64>() / bplc.len() as f64)
    };
    let (bplc_cost, bplc_return) = (bplc_mean(|b| b.eval_cost_per_step), bplc_mean(|b| b.eval_return));
    Ok(CopoNeural {
        settings: s.clone(),
        cost_ok: mean_cost <= s.budget + 0.05,
        reward_ok: mean_return > baseline_return,
        seeds,
        mean_eval_cost_per_step: mean_cost,
        mean_eval_return: mean_return,
        bplc_mean_eval_cost_per_step: bplc_cost,
        bplc_mean_eval_return: bplc_return,
        baseline_return,
    })
}

impl CopoNeural {
    pub fn markdown(&self) -> String {
        let f = |v: f64| format!("{v:.3}");
        let mut rows: Vec<Vec<String>> = self
            .seeds
            .iter()
            .map(|r| {
                vec![
                    r.seed.to_string(),
                    f(r.data_cost_per_step),
                    f(r.data_return),
                    f(r.lambda),
                    f(r.cost_estimate),
                    r.cost_upper_bound.map_or("—".into(), f),
                    r.served_cost_estimate.map_or("—".into(), f),
                    r.served_cost_upper_bound.map_or("—".into(), f),
                    r.feasible
                        .map_or("—".into(), |x| if x { "yes".into() } else { "no".into() }),
                    f(r.eval_cost_per_step),
                    f(r.eval_return),
                    r.bplc.as_ref().map_or("—".into(), |b| f(b.lambda)),
                    r.bplc.as_ref().map_or("—".into(), |b| f(b.cost_estimate)),
                    r.bplc.as_ref().map_or("—".into(), |b| f(b.eval_cost_per_step)),
                    r.bplc.as_ref().map_or("—".into(), |b| f(b.eval_return)),
                ]
            })
            .collect();
        rows.push(vec![
            "mean".into(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            f(self.mean_eval_cost_per_step),
            f(self.mean_eval_return),
            String::new(),
            String::new(),
            self.bplc_mean_eval_cost_per_step.map_or("—".into(), f),
            self.bplc_mean_eval_return.map_or("—".into(), f),
        ]);
        let table = super::table::markdown(
            &[
                "seed",
                "data cost/step",
                "data return",
                "λ",
                "E_d*[c]",
                "cost UB",
                "served est. cost",
                "served UB",
                "feasible",
                "closed-loop cost/step",
                "closed-loop return",
                "BPLC λ",
                "BPLC est. cost",
                "BPLC closed-loop cost/step",
                "BPLC closed-loop return",
            ],
            &rows,
        );
        format!(
            "{table}\nT15 (β = {}): mean closed-loop cost/step {} ≤ β + 0.05: **{}**; mean return {} above the zero-cost baseline (standing still, return {}): **{}**.\n",
            self.settings.budget,
            f(self.mean_eval_cost_per_step),
            if self.cost_ok { "yes" } else { "no" },
            f(self.mean_eval_return),
            f(self.baseline_return),
            if self.reward_ok { "yes" } else { "no" },
        )
    }
}

fn copo_name() -> String {
    "copo".into()
}
