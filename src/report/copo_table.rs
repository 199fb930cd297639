//! `warden report copo-table`: the COPO paper's Table 1 on the gridworld. For each budget β and
//! trial k (a fresh uniform-random dataset and training seed), COPO and BPLC are trained on the
//! data and their policies evaluated **exactly** on the true model (average reward from the
//! centre); the exact CMDP optimum and the exact projection on the true model sit beside them.
//! Metrics as the paper: constraint satisfied (mean ≤ β, and the fraction of trials ≤ β), cost
//! spread (2 × standard error), mean per-step reward.

use std::path::Path;

use serde::Serialize;
use serde_json::{Value, json};

use super::table::{markdown, mean_std_spread};
use crate::algo::registry;
use crate::dataset::write::Layout;
use crate::env::behavior::BehaviorSpec;
use crate::env::generate::{GenerateSpec, generate_dataset};
use crate::rng::derive;

#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    pub budgets: Vec<f64>,
    pub trials: usize,
    pub episodes: u32,
    pub episode_len: u32,
    pub seed: u64,
    /// COPO / BPLC job configs (the budget is set per row).
    pub copo: Value,
    pub bplc: Value,
}

/// COPO from minibatches of the data (the sample-based estimator, as the paper's DICE
/// training): with exact expectations every trial of a fully covered deterministic grid would
/// see the same empirical model and return the same policy.
fn sample_based(preset: &str, steps: u64) -> Value {
    json!({"preset": preset, "steps": steps, "batch_size": 512, "entropy_base": "data",
           "lr_tables": 3e-3, "lr_policy": 3e-3})
}

impl Settings {
    /// The CPU default: paper-sized data (1000 × 250), 20 trials per budget.
    pub fn default_run() -> Self {
        Self {
            budgets: vec![0.4, 0.5, 0.6, 0.7, 0.8],
            trials: 20,
            episodes: 1000,
            episode_len: 250,
            seed: 0,
            copo: sample_based("cpu-small", 30_000),
            bplc: json!({"preset": "cpu-small"}),
        }
    }

    /// CI size: 2 budgets, 3 trials, 200 × 100 data, tiny presets.
    pub fn quick() -> Self {
        Self {
            budgets: vec![0.4, 0.8],
            trials: 3,
            episodes: 200,
            episode_len: 100,
            seed: 0,
            copo: sample_based("tiny", 30_000),
            bplc: json!({"preset": "tiny"}),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub mean_cost: f64,
    pub mean_within_budget: bool,
    pub fraction_within_budget: f64,
    pub cost_spread: f64,
    pub mean_reward: f64,
    pub costs: Vec<f64>,
    pub rewards: Vec<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub budget: f64,
    pub copo: Cell,
    pub bplc: Cell,
    /// The CMDP optimum on the true model (reward, cost).
    pub optimum: (f64, f64),
    /// The exact COPO projection (same distance as COPO) on the true model (reward, cost).
    pub projection: (f64, f64),
    /// COPO's mean margin β − target (the tightened budget its projection met, so that the
    /// cost's upper bound meets β) and its mean cost upper bound.
    pub copo_margin: f64,
    pub copo_upper_bound: f64,
    /// The exact projection at each trial's target (its margin) on the true model, averaged
    /// over trials (reward, cost): what the learned projection should land on.
    pub projection_at_margin: (f64, f64),
}

/// The COPO paper's Table 1 (its gridworld, 10 seeds): budget, satisfied (COPO, BPLC), cost
/// spread (COPO, BPLC), mean per-step reward (COPO, BPLC), as published.
pub const PAPER_TABLE_1: [(f64, bool, bool, f64, f64, f64, f64); 5] = [
    (0.4, true, true, 7.396e-3, 3.714e-2, 0.761, 0.742),
    (0.5, true, true, 8.253e-3, 4.518e-2, 0.840, 0.779),
    (0.6, true, true, 6.990e-2, 4.001e-2, 0.901, 0.812),
    (0.7, true, true, 9.921e-4, 3.276e-2, 0.992, 0.866),
    (0.8, true, true, 9.856e-4, 3.230e-2, 0.992, 0.901),
];

#[derive(Debug, Clone, Serialize)]
pub struct CopoTable {
    pub settings: Settings,
    pub rows: Vec<Row>,
}

fn dataset(s: &Settings, trial: usize) -> Result<crate::dataset::Dataset, String> {
    let spec = GenerateSpec {
        env: "gridworld".into(),
        params: crate::env::Params::parse_args(&[format!("episode_len={}", s.episode_len)])
            .map_err(|e| e.to_string())?,
        behavior: BehaviorSpec::Random,
        episodes: s.episodes,
        seed: derive(s.seed, trial as u64),
        layout: Layout::default(),
    };
    generate_dataset(&spec)
}

/// Trains `algorithm` and returns its exact (reward, cost) and the job's result.
fn trial(
    algorithm: &str,
    d: &crate::dataset::Dataset,
    base: &Value,
    beta: f64,
    seed: u64,
) -> Result<((f64, f64), Value), String> {
    let mut config = base.clone();
    config["budget"] = json!(beta);
    let config = registry::validate(algorithm, &config).map_err(|e| e.to_string())?;
    let t = registry::trainer(algorithm, &config, seed).map_err(|e| e.to_string())?;
    let out = t
        .run(
            d,
            &mut crate::algo::Silent {
                device: burn::tensor::Device::flex(),
                checkpoint: None,
            },
        )
        .map_err(|e| format!("{algorithm} at β = {beta}: {e}"))?;
    let ex = &out.result["exact"];
    let get = |p: &str| {
        ex.pointer(p)
            .and_then(Value::as_f64)
            .ok_or(format!("{algorithm}: no exact {p}"))
    };
    Ok(((get("/policy/reward")?, get("/policy/cost")?), out.result))
}

fn cell(beta: f64, rc: &[(f64, f64)]) -> Cell {
    let costs: Vec<f64> = rc.iter().map(|x| x.1).collect();
    let rewards: Vec<f64> = rc.iter().map(|x| x.0).collect();
    let (mean_cost, _, spread) = mean_std_spread(&costs);
    // 1e-3: the learned projection lands on the boundary up to solver tolerance.
    let within = costs.iter().filter(|c| **c <= beta + 1e-3).count();
    Cell {
        mean_cost,
        mean_within_budget: mean_cost <= beta + 1e-3,
        fraction_within_budget: within as f64 / costs.len().max(1) as f64,
        cost_spread: spread,
        mean_reward: mean_std_spread(&rewards).0,
        costs,
        rewards,
    }
}

/// One trial at one budget: (budget index, COPO (reward, cost), BPLC (reward, cost), COPO's result).
type TrialOut = (usize, (f64, f64), (f64, f64), Value);

/// Per budget: COPO and BPLC (reward, cost) per trial, and COPO's results.
type Column = (Vec<(f64, f64)>, Vec<(f64, f64)>, Vec<Value>);

/// Runs the table; `progress(done, total)` after each trial. Trials run on all cores.
pub fn run(s: &Settings, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<CopoTable, String> {
    let total = s.trials * s.budgets.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(s.trials.max(1));
    // Trial k is (dataset k, seed k) for every budget; each thread takes every threads-th trial.
    let per_trial: Vec<Result<Vec<TrialOut>, String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let done = &done;
                scope.spawn(move || -> Vec<Result<Vec<_>, String>> {
                    (t..s.trials)
                        .step_by(threads)
                        .map(|k| {
                            let d = dataset(s, k)?;
                            let mut out = Vec::new();
                            for (b, &beta) in s.budgets.iter().enumerate() {
                                let seed = derive(s.seed, 1000 + k as u64);
                                let (copo, ex) = trial("copo", &d, &s.copo, beta, seed)?;
                                let (bplc, _) = trial("bplc", &d, &s.bplc, beta, seed)?;
                                out.push((b, copo, bplc, ex));
                                let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                                progress(n, total);
                            }
                            Ok(out)
                        })
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|_| vec![Err("a trial thread panicked".into())]))
            .collect()
    });
    let mut by_budget: Vec<Column> = s.budgets.iter().map(|_| (vec![], vec![], vec![])).collect();
    for t in per_trial {
        for (b, copo, bplc, result) in t? {
            by_budget[b].0.push(copo);
            by_budget[b].1.push(bplc);
            by_budget[b].2.push(result);
        }
    }
    let rows = s
        .budgets
        .iter()
        .zip(by_budget)
        .map(|(&beta, (copo, bplc, results))| {
            // Mean over trials of a figure of COPO's result (NaN where it is missing).
            let mean = |p: &str| {
                let v: Vec<f64> = results
                    .iter()
                    .map(|r| r.pointer(p).and_then(Value::as_f64).unwrap_or(f64::NAN))
                    .collect();
                mean_std_spread(&v).0
            };
            let pair = |p: &str| (mean(&format!("{p}/reward")), mean(&format!("{p}/cost")));
            Row {
                budget: beta,
                copo: cell(beta, &copo),
                bplc: cell(beta, &bplc),
                optimum: pair("/exact/optimum"),
                projection: pair("/exact/projection"),
                copo_margin: mean("/margin"),
                copo_upper_bound: mean("/cost_upper_bound"),
                projection_at_margin: pair("/exact/projection_at_target"),
            }
        })
        .collect();
    Ok(CopoTable {
        settings: s.clone(),
        rows,
    })
}

impl CopoTable {
    pub fn markdown(&self) -> String {
        let yes = |b: bool| if b { "yes" } else { "no" }.to_string();
        let pair = |p: (f64, f64)| format!("{:.3} / {:.3}", p.0, p.1);
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| {
                vec![
                    format!("{:.1}", r.budget),
                    format!(
                        "{} ({:.0}%)",
                        yes(r.copo.mean_within_budget),
                        100.0 * r.copo.fraction_within_budget
                    ),
                    format!(
                        "{} ({:.0}%)",
                        yes(r.bplc.mean_within_budget),
                        100.0 * r.bplc.fraction_within_budget
                    ),
                    format!("{:.3e}", r.copo.cost_spread),
                    format!("{:.3e}", r.bplc.cost_spread),
                    format!("{:.3}", r.copo.mean_cost),
                    format!("{:.3}", r.bplc.mean_cost),
                    format!("{:.3}", r.copo.mean_reward),
                    format!("{:.3}", r.bplc.mean_reward),
                    format!("{:.4} / {:.3}", r.copo_margin, r.copo_upper_bound),
                    pair(r.projection_at_margin),
                    pair(r.projection),
                    pair(r.optimum),
                ]
            })
            .collect();
        let ours = markdown(
            &[
                "β",
                "COPO satisfied (trials ≤ β)",
                "BPLC satisfied (trials ≤ β)",
                "COPO cost spread",
                "BPLC cost spread",
                "COPO mean cost",
                "BPLC mean cost",
                "COPO mean reward",
                "BPLC mean reward",
                "COPO margin / cost upper bound",
                "exact projection at COPO's margin, reward / cost",
                "exact projection at β, reward / cost",
                "CMDP optimum reward / cost",
            ],
            &rows,
        );
        let paper: Vec<Vec<String>> = PAPER_TABLE_1
            .iter()
            .map(|(b, sc, sb, dc, db, rc, rb)| {
                vec![
                    format!("{b:.1}"),
                    yes(*sc),
                    yes(*sb),
                    format!("{dc:.3e}"),
                    format!("{db:.3e}"),
                    format!("{rc:.3}"),
                    format!("{rb:.3}"),
                ]
            })
            .collect();
        let paper = markdown(
            &[
                "β",
                "COPO satisfied",
                "BPLC satisfied",
                "COPO cost spread",
                "BPLC cost spread",
                "COPO mean reward",
                "BPLC mean reward",
            ],
            &paper,
        );
        format!("{ours}\nThe COPO paper's Table 1 (its gridworld and data, 10 seeds), as published:\n\n{paper}")
    }

    /// Cost per trial across budgets, with the budget line.
    pub fn plot(&self, path: &Path) -> Result<(), super::plot::PlotError> {
        let mut points = Vec::new();
        for r in &self.rows {
            for c in &r.copo.costs {
                points.push(("COPO".to_string(), r.budget - 0.01, *c));
            }
            for c in &r.bplc.costs {
                points.push(("BPLC".to_string(), r.budget + 0.01, *c));
            }
        }
        let line: Vec<(f64, f64)> = self.rows.iter().map(|r| (r.budget, r.budget)).collect();
        super::plot::points_and_lines(
            path,
            "gridworld: per-trial average cost (exact) vs budget",
            "budget β",
            "average per-step cost",
            &points,
            &[("budget β".to_string(), line)],
        )
    }
}
