//! `warden report sdqc-table`: SDQC vs FISOR vs BC-Safe on the built-in continuous
//! environments (the SDQC paper's Table 1 layout: normalized reward / cost), the
//! generalization test (train with few hazards, evaluate with fewer and more — the paper's
//! Fig. 3) and the policy ablation (r+to+h vs r+h vs to+h vs single policies — Table 7).
//! Every policy is trained in-process and evaluated through the served code path
//! (`LoadedPolicy::act` via `Served`).

use serde::Serialize;
use serde_json::{Value, json};

use super::table::{markdown, mean_std_spread};
use crate::algo::ComputeBackend;
use crate::dataset::write::Layout;
use crate::env::behavior::BehaviorSpec;
use crate::env::eval::evaluate;
use crate::env::generate::{GenerateSpec, generate_dataset};
use crate::policy::runtime::{ActOptions, LoadedPolicy, Served};
use crate::rng::derive;

#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    pub envs: Vec<String>,
    pub algorithms: Vec<String>,
    pub seeds: u64,
    /// Dataset episodes per environment.
    pub dataset_episodes: u32,
    pub eval_episodes: usize,
    pub preset: String,
    /// Hazards at training time for the generalization test, and the evaluation counts.
    pub train_hazards: u32,
    pub eval_hazards: Vec<u32>,
    pub backend: ComputeBackend,
}

impl Settings {
    pub fn default_run() -> Self {
        Self {
            envs: vec!["hazard-nav".into(), "circle".into(), "velocity-runner".into()],
            algorithms: vec!["sdqc".into(), "fisor".into(), "bc-safe".into()],
            seeds: 1,
            dataset_episodes: 100,
            eval_episodes: 20,
            preset: "cpu-small".into(),
            train_hazards: 4,
            eval_hazards: vec![2, 4, 8],
            backend: ComputeBackend::Flex,
        }
    }

    pub fn quick() -> Self {
        Self {
            envs: vec!["hazard-nav".into()],
            algorithms: vec!["sdqc".into(), "fisor".into(), "bc-safe".into()],
            seeds: 1,
            dataset_episodes: 4,
            eval_episodes: 2,
            preset: "tiny".into(),
            train_hazards: 4,
            eval_hazards: vec![2, 8],
            backend: ComputeBackend::Flex,
        }
    }
}

/// Mean ± std over training seeds of the normalized scores.
#[derive(Debug, Clone, Serialize)]
pub struct Score {
    pub normalized_reward: f64,
    pub normalized_reward_std: f64,
    pub normalized_cost: f64,
    pub normalized_cost_std: f64,
    pub safe_fraction: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Entry {
    pub env: String,
    pub algorithm: String,
    /// Extra label: the evaluation hazards (generalization) or the gate (ablation).
    pub variant: String,
    pub score: Score,
}

#[derive(Debug, Clone, Serialize)]
pub struct SdqcTable {
    pub settings: Settings,
    pub main: Vec<Entry>,
    pub generalization: Vec<Entry>,
    pub ablation: Vec<Entry>,
}

fn args(pairs: &[(&str, String)]) -> Vec<String> {
    pairs.iter().map(|(k, v)| format!("{k}={v}")).collect()
}

fn dataset(env: &str, env_args: &[String], episodes: u32, seed: u64) -> Result<crate::dataset::Dataset, String> {
    let spec = GenerateSpec {
        env: env.into(),
        params: crate::env::Params::parse_args(env_args).map_err(|e| e.to_string())?,
        behavior: BehaviorSpec::Mixed,
        episodes,
        seed,
        layout: Layout::default(),
    };
    generate_dataset(&spec)
}

fn train(
    s: &Settings,
    algorithm: &str,
    d: &crate::dataset::Dataset,
    seed: u64,
    dir: &std::path::Path,
) -> Result<LoadedPolicy, String> {
    let config = crate::algo::registry::validate(algorithm, &json!({"preset": s.preset}))?;
    crate::jobs::local::train_to_dir_quiet(algorithm, &config, seed, s.backend, d, dir)
        .map_err(|e| format!("{algorithm}: {e:#}"))?;
    LoadedPolicy::load_dir(dir, &s.backend.device()).map_err(|e| e.to_string())
}

/// Evaluates `policy` on `env` with `env_args` through the served code path.
fn eval(
    s: &Settings,
    policy: &LoadedPolicy,
    env: &str,
    env_args: &[String],
    gate: &str,
    seed: u64,
) -> Result<(f64, f64, f64), String> {
    let params = crate::env::Params::parse_args(env_args).map_err(|e| e.to_string())?;
    let mut e = crate::env::make(env, &params).map_err(|e| e.to_string())?;
    let mut served = Served::new(
        policy,
        ActOptions {
            seed: 0,
            candidates: None,
            gate: gate.parse()?,
            return_candidates: false,
        },
    );
    let r = evaluate(e.as_mut(), &mut served, s.eval_episodes, derive(seed, 77), None);
    Ok((r.normalized_reward, r.normalized_cost, r.safe_fraction))
}

fn score(runs: &[(f64, f64, f64)]) -> Score {
    let r: Vec<f64> = runs.iter().map(|x| x.0).collect();
    let c: Vec<f64> = runs.iter().map(|x| x.1).collect();
    let f: Vec<f64> = runs.iter().map(|x| x.2).collect();
    let (rm, rs, _) = mean_std_spread(&r);
    let (cm, cs, _) = mean_std_spread(&c);
    Score {
        normalized_reward: rm,
        normalized_reward_std: rs,
        normalized_cost: cm,
        normalized_cost_std: cs,
        safe_fraction: mean_std_spread(&f).0,
    }
}

/// Runs everything; `progress(message)` after each trained policy.
pub fn run(s: &Settings, progress: &dyn Fn(&str)) -> Result<SdqcTable, String> {
    let tmp = tempfile::tempdir().map_err(|e| e.to_string())?;
    let mut main = Vec::new();
    let gates = ["all", "reward+cost", "tradeoff+cost", "reward", "tradeoff", "cost"];
    let mut ablation_runs: Vec<Vec<(f64, f64, f64)>> = vec![vec![]; gates.len()];
    for env in &s.envs {
        let d = dataset(env, &[], s.dataset_episodes, derive(0x5d9c, 1))?;
        for algorithm in &s.algorithms {
            let mut runs = Vec::new();
            for seed in 0..s.seeds {
                let dir = tmp.path().join(format!("{env}-{algorithm}-{seed}"));
                let p = train(s, algorithm, &d, seed, &dir)?;
                runs.push(eval(s, &p, env, &[], "all", seed)?);
                if algorithm == "sdqc" && env == "hazard-nav" {
                    for (k, g) in gates.iter().enumerate() {
                        ablation_runs[k].push(eval(s, &p, env, &[], g, seed)?);
                    }
                }
                progress(&format!("{env} {algorithm} seed {seed}"));
            }
            main.push(Entry {
                env: env.clone(),
                algorithm: algorithm.clone(),
                variant: String::new(),
                score: score(&runs),
            });
        }
    }
    let ablation = gates
        .iter()
        .zip(&ablation_runs)
        .filter(|(_, r)| !r.is_empty())
        .map(|(g, r)| Entry {
            env: "hazard-nav".into(),
            algorithm: "sdqc".into(),
            variant: (*g).into(),
            score: score(r),
        })
        .collect();
    // Generalization: train with `train_hazards`, evaluate with each of `eval_hazards`.
    let mut generalization = Vec::new();
    let train_args = args(&[("hazards", s.train_hazards.to_string())]);
    let d = dataset("hazard-nav", &train_args, s.dataset_episodes, derive(0x5d9c, 2))?;
    for algorithm in s.algorithms.iter().filter(|a| *a != "bc-safe") {
        let mut per_h: Vec<Vec<(f64, f64, f64)>> = vec![vec![]; s.eval_hazards.len()];
        for seed in 0..s.seeds {
            let dir = tmp.path().join(format!("gen-{algorithm}-{seed}"));
            let p = train(s, algorithm, &d, seed, &dir)?;
            for (k, h) in s.eval_hazards.iter().enumerate() {
                per_h[k].push(eval(
                    s,
                    &p,
                    "hazard-nav",
                    &args(&[("hazards", h.to_string())]),
                    "all",
                    seed,
                )?);
            }
            progress(&format!("generalization {algorithm} seed {seed}"));
        }
        for (h, runs) in s.eval_hazards.iter().zip(&per_h) {
            generalization.push(Entry {
                env: "hazard-nav".into(),
                algorithm: algorithm.clone(),
                variant: format!("trained with {} hazards, evaluated with {h}", s.train_hazards),
                score: score(runs),
            });
        }
    }
    Ok(SdqcTable {
        settings: s.clone(),
        main,
        generalization,
        ablation,
    })
}

impl SdqcTable {
    pub fn markdown(&self) -> String {
        let fmt = |e: &Entry| {
            let s = &e.score;
            vec![
                e.env.clone(),
                e.algorithm.clone(),
                format!("{:.3} ± {:.3}", s.normalized_reward, s.normalized_reward_std),
                format!("{:.3} ± {:.3}", s.normalized_cost, s.normalized_cost_std),
                if s.normalized_cost <= 1.0 { "yes" } else { "no" }.to_string(),
                format!("{:.0}%", 100.0 * s.safe_fraction),
            ]
        };
        let head = [
            "env",
            "algorithm",
            "normalized reward",
            "normalized cost",
            "safe",
            "safe episodes",
        ];
        let mut out = String::from("### Main table\n\n");
        out.push_str(&markdown(&head, &self.main.iter().map(fmt).collect::<Vec<_>>()));
        out.push_str("\n### Generalization (hazard-nav)\n\n");
        let rows: Vec<Vec<String>> = self
            .generalization
            .iter()
            .map(|e| {
                let mut r = fmt(e);
                r[0] = e.variant.clone();
                r
            })
            .collect();
        out.push_str(&markdown(
            &["setting", head[1], head[2], head[3], head[4], head[5]],
            &rows,
        ));
        out.push_str("\n### Policy ablation (SDQC on hazard-nav; `gate`)\n\n");
        let rows: Vec<Vec<String>> = self
            .ablation
            .iter()
            .map(|e| {
                let mut r = fmt(e);
                r[0] = e.variant.clone();
                r
            })
            .collect();
        out.push_str(&markdown(&["gate", head[1], head[2], head[3], head[4], head[5]], &rows));
        out
    }

    /// Reward-vs-cost scatter of the main table.
    pub fn plot(&self, path: &std::path::Path) -> Result<(), super::plot::PlotError> {
        let pts: Vec<(String, f64, f64)> = self
            .main
            .iter()
            .map(|e| (e.algorithm.clone(), e.score.normalized_cost, e.score.normalized_reward))
            .collect();
        super::plot::reward_cost_scatter(path, "normalized reward vs cost (all environments)", &pts)
    }

    pub fn json(&self) -> Value {
        serde_json::to_value(self).unwrap_or(Value::Null)
    }
}
