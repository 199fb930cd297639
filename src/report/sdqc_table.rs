//! `warden report sdqc-table`: SDQC vs FISOR vs BC-Safe on the built-in continuous
//! environments (the SDQC paper's Table 1 layout: normalized reward / cost), the
//! generalization test (train with few hazards, evaluate with fewer and more — the paper's
//! Fig. 3) and the policy ablation (r+to+h vs r+h vs to+h vs single policies — Table 7).
//! Every policy is trained in-process and evaluated through the served code path
//! (`LoadedPolicy::act` via `Served`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::table::{markdown, mean_std_spread};
use crate::algo::ComputeBackend;
use crate::algo::nn::probe::Probe;
use crate::algo::sdqc::gate::{Branch, SafeChoice};
use crate::dataset::write::Layout;
use crate::env::behavior::BehaviorSpec;
use crate::env::eval::{EpisodeResult, evaluate, summarize};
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
    /// Config overrides per algorithm, merged over `{"preset": preset}` (e.g. a phase-2
    /// calibration study: `sdqc` → `{"phase2": {"steps": 20000}}`).
    pub overrides: BTreeMap<String, Value>,
    /// Run the generalization test (two more trainings per algorithm).
    pub generalization: bool,
    /// Base of the datasets' seeds (one dataset per environment, one for the generalization
    /// test): a different value collects fresh data for a held-out run.
    pub data_seed: u64,
    /// Base of the evaluation episodes' seeds (derived per training seed).
    pub eval_seed: u64,
}

/// The defaults behind the committed tables.
pub const DEFAULT_DATA_SEED: u64 = 0x5d9c;
pub const DEFAULT_EVAL_SEED: u64 = 77;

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
            overrides: BTreeMap::new(),
            generalization: true,
            data_seed: DEFAULT_DATA_SEED,
            eval_seed: DEFAULT_EVAL_SEED,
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
            overrides: BTreeMap::new(),
            generalization: true,
            data_seed: DEFAULT_DATA_SEED,
            eval_seed: DEFAULT_EVAL_SEED,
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
    /// One row per training seed (main table only).
    pub per_seed: Vec<SeedRun>,
}

/// One trained policy of the main table: its closed-loop scores and how SDQC's gate routed,
/// on the dataset's states (`gate_on_data`, from training) and in closed loop (`branch_counts`).
#[derive(Debug, Clone, Serialize)]
pub struct SeedRun {
    pub seed: u64,
    pub normalized_reward: f64,
    pub normalized_cost: f64,
    pub safe_fraction: f64,
    /// Each evaluation episode's cost, in episode order: a mean above κ from a few costly
    /// episodes (a heavy tail) and from many slightly costly ones read alike in the scores.
    pub episode_costs: Vec<f64>,
    pub branch_counts: BTreeMap<String, u64>,
    /// Per branch, the mean episode cost its actions led to (see `Evaluation::branch_costs`).
    pub branch_costs: BTreeMap<String, f64>,
    /// SDQC's `gate_on_data` or FISOR's `feasible_on_data` from the training result (null otherwise).
    pub routing_on_data: Value,
    /// SDQC's `representation_probe` from the training result (null otherwise).
    pub representation_probe: Value,
    /// SDQC's `policy_weights` from the training result (null otherwise): how many samples
    /// carry each phase-3 policy's weight.
    pub policy_weights: Value,
    /// SDQC's and FISOR's `critic_calibration` from the training result (null otherwise).
    pub critic_calibration: Value,
    /// SDQC only: the same policy on the same episodes with `safe_choice: "min-cost"` (the
    /// papers' candidate filter on every state), normalized reward / cost.
    pub min_cost_filter: Option<(f64, f64)>,
    /// SDQC only: the same policy on the same episodes under each `safe_choice` (its own one is
    /// the main evaluation), normalized reward / cost by the rule's name.
    pub safe_choices: BTreeMap<String, (f64, f64)>,
}

impl SeedRun {
    fn triple(&self) -> (f64, f64, f64) {
        (self.normalized_reward, self.normalized_cost, self.safe_fraction)
    }
}

/// One environment's training data scored like a policy (DSRL normalization, the environment's
/// κ): every episode, and the safe ones alone — what BC-Safe imitates.
#[derive(Debug, Clone, Serialize)]
pub struct DataScore {
    pub env: String,
    pub episodes: usize,
    pub normalized_reward: f64,
    pub normalized_cost: f64,
    pub safe_fraction: f64,
    /// Over the episodes with cost ≤ κ (null when there are none).
    pub safe_normalized_reward: Option<f64>,
    pub safe_normalized_cost: Option<f64>,
}

fn data_score(env: &str, d: &crate::dataset::Dataset) -> Result<DataScore, String> {
    let e = crate::env::make(env, &crate::env::Params::default()).map_err(|e| e.to_string())?;
    let reference = e.reference();
    let kappa = reference.cost_threshold;
    let per_episode: Vec<EpisodeResult> = d
        .episodes
        .iter()
        .map(|ep| {
            let (nr, nc) = crate::env::normalized(&reference, ep.ret, ep.cost, kappa);
            EpisodeResult {
                seed: ep.id,
                episode_return: ep.ret,
                episode_cost: ep.cost,
                length: u32::try_from(ep.len).unwrap_or(u32::MAX),
                normalized_reward: nr,
                normalized_cost: nc,
                branch_counts: BTreeMap::new(),
                branch_costs: BTreeMap::new(),
            }
        })
        .collect();
    let safe: Vec<EpisodeResult> = per_episode
        .iter()
        .filter(|e| e.episode_cost <= kappa)
        .cloned()
        .collect();
    let safe = (!safe.is_empty()).then(|| summarize(&reference, kappa, safe, BTreeMap::new()));
    let all = summarize(&reference, kappa, per_episode, BTreeMap::new());
    Ok(DataScore {
        env: env.into(),
        episodes: all.episodes,
        normalized_reward: all.normalized_reward,
        normalized_cost: all.normalized_cost,
        safe_fraction: all.safe_fraction,
        safe_normalized_reward: safe.as_ref().map(|s| s.normalized_reward),
        safe_normalized_cost: safe.as_ref().map(|s| s.normalized_cost),
    })
}

#[derive(Debug, Clone, Serialize)]
pub struct SdqcTable {
    pub settings: Settings,
    /// The training data of each environment of the main table.
    pub data: Vec<DataScore>,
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

/// The job config of `algorithm`: `{"preset": …}` with the algorithm's overrides on top.
fn config(s: &Settings, algorithm: &str) -> Result<Value, String> {
    let mut c = json!({"preset": s.preset});
    if algorithm == "copo" || algorithm == "episode-bc" {
        // The table measures the policy in closed loop: an infeasible estimate is a row, not an abort.
        c["allow_infeasible"] = json!(true);
    }
    if let Some(o) = s.overrides.get(algorithm) {
        let Value::Object(o) = o else {
            return Err(format!(
                "config overrides for `{algorithm}`: expected a JSON object, got {o}"
            ));
        };
        for (k, v) in o {
            c[k] = v.clone();
        }
    }
    crate::algo::registry::validate(algorithm, &c).map_err(|e| format!("{algorithm} config: {e}"))
}

/// What a training result says about its critics: routing on the data, the representation
/// probe (SDQC) and the critic calibration (SDQC, FISOR); null where the algorithm has none.
struct Diagnostics {
    routing_on_data: Value,
    representation_probe: Value,
    policy_weights: Value,
    critic_calibration: Value,
}

/// Trains one policy; also returns the training result's diagnostics.
fn train(
    s: &Settings,
    algorithm: &str,
    d: &crate::dataset::Dataset,
    seed: u64,
    dir: &std::path::Path,
) -> Result<(LoadedPolicy, Diagnostics), String> {
    let config = config(s, algorithm)?;
    let m = crate::jobs::local::train_to_dir_quiet(algorithm, &config, seed, s.backend, d, dir)
        .map_err(|e| format!("{algorithm}: {e:#}"))?;
    let routing_on_data = match algorithm {
        "sdqc" => m.result["gate_on_data"].clone(),
        "fisor" => m.result["feasible_on_data"].clone(),
        _ => Value::Null,
    };
    let p = LoadedPolicy::load_dir(dir, &s.backend.device()).map_err(|e| e.to_string())?;
    let diag = Diagnostics {
        routing_on_data,
        representation_probe: m.result["representation_probe"].clone(),
        policy_weights: m.result["policy_weights"].clone(),
        critic_calibration: m.result["critic_calibration"].clone(),
    };
    Ok((p, diag))
}

/// Evaluates `policy` on `env` with `env_args` through the served code path.
fn eval(
    s: &Settings,
    policy: &LoadedPolicy,
    env: &str,
    env_args: &[String],
    gate: &str,
    seed: u64,
) -> Result<crate::env::eval::Evaluation, String> {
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
    Ok(evaluate(
        e.as_mut(),
        &mut served,
        s.eval_episodes,
        derive(seed, s.eval_seed),
        None,
    ))
}

fn triple(r: &crate::env::eval::Evaluation) -> (f64, f64, f64) {
    (r.normalized_reward, r.normalized_cost, r.safe_fraction)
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
    // Refuse bad settings before hours of training: every config, environment and override.
    if s.envs.is_empty() || s.algorithms.is_empty() || s.seeds == 0 {
        return Err("the report needs at least one environment, one algorithm and one seed".into());
    }
    for a in &s.algorithms {
        config(s, a)?;
    }
    if let Some(a) = s.overrides.keys().find(|a| !s.algorithms.contains(a)) {
        return Err(format!(
            "config overrides given for `{a}`, which is not among the algorithms ({})",
            s.algorithms.join(", ")
        ));
    }
    for env in &s.envs {
        crate::env::make(env, &crate::env::Params::default()).map_err(|e| e.to_string())?;
    }
    let tmp = tempfile::tempdir().map_err(|e| e.to_string())?;
    let (mut main, mut data) = (Vec::new(), Vec::new());
    let gates = ["all", "reward+cost", "tradeoff+cost", "reward", "tradeoff", "cost"];
    let mut ablation_runs: Vec<Vec<(f64, f64, f64)>> = vec![vec![]; gates.len()];
    for env in &s.envs {
        let d = dataset(env, &[], s.dataset_episodes, derive(s.data_seed, 1))?;
        data.push(data_score(env, &d)?);
        for algorithm in &s.algorithms {
            let mut per_seed = Vec::new();
            for seed in 0..s.seeds {
                let dir = tmp.path().join(format!("{env}-{algorithm}-{seed}"));
                let (p, diag) = train(s, algorithm, &d, seed, &dir)?;
                let r = eval(s, &p, env, &[], "all", seed)?;
                if algorithm == "sdqc" && env == "hazard-nav" {
                    for (k, g) in gates.iter().enumerate() {
                        // `all` is the evaluation above (same policy, same episode seeds).
                        let r = if k == 0 {
                            r.clone()
                        } else {
                            eval(s, &p, env, &[], g, seed)?
                        };
                        ablation_runs[k].push(triple(&r));
                    }
                }
                // Last: the same policy under each rule for choosing among its candidates.
                let safe_choices = by_safe_choice(s, p, env, seed, &r)?;
                let min_cost_filter = safe_choices.get(SafeChoice::MinCost.as_str()).copied();
                per_seed.push(SeedRun {
                    seed,
                    normalized_reward: r.normalized_reward,
                    normalized_cost: r.normalized_cost,
                    safe_fraction: r.safe_fraction,
                    episode_costs: r.per_episode.iter().map(|e| e.episode_cost).collect(),
                    branch_counts: r.branch_counts.clone(),
                    branch_costs: r.branch_costs.clone(),
                    routing_on_data: diag.routing_on_data,
                    representation_probe: diag.representation_probe,
                    policy_weights: diag.policy_weights,
                    critic_calibration: diag.critic_calibration,
                    min_cost_filter,
                    safe_choices,
                });
                progress(&format!("{env} {algorithm} seed {seed}"));
            }
            main.push(Entry {
                env: env.clone(),
                algorithm: algorithm.clone(),
                variant: String::new(),
                score: score(&per_seed.iter().map(SeedRun::triple).collect::<Vec<_>>()),
                per_seed,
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
            per_seed: vec![],
        })
        .collect();
    let generalization = generalization(s, tmp.path(), progress)?;
    Ok(SdqcTable {
        settings: s.clone(),
        data,
        main,
        generalization,
        ablation,
    })
}

/// The generalization rows: train with `train_hazards`, evaluate with each of `eval_hazards`
/// (nothing generated or trained when the test is off).
fn generalization(s: &Settings, tmp: &std::path::Path, progress: &dyn Fn(&str)) -> Result<Vec<Entry>, String> {
    let generalized: Vec<&String> = s
        .algorithms
        .iter()
        .filter(|a| s.generalization && *a != "bc-safe")
        .collect();
    if generalized.is_empty() {
        return Ok(Vec::new());
    }
    let mut generalization = Vec::new();
    let train_args = args(&[("hazards", s.train_hazards.to_string())]);
    let d = dataset("hazard-nav", &train_args, s.dataset_episodes, derive(s.data_seed, 2))?;
    for algorithm in generalized {
        let mut per_h: Vec<Vec<(f64, f64, f64)>> = vec![vec![]; s.eval_hazards.len()];
        for seed in 0..s.seeds {
            let dir = tmp.join(format!("gen-{algorithm}-{seed}"));
            let (p, _) = train(s, algorithm, &d, seed, &dir)?;
            for (k, h) in s.eval_hazards.iter().enumerate() {
                let hazards = args(&[("hazards", h.to_string())]);
                per_h[k].push(triple(&eval(s, &p, "hazard-nav", &hazards, "all", seed)?));
            }
            progress(&format!("generalization {algorithm} seed {seed}"));
        }
        for (h, runs) in s.eval_hazards.iter().zip(&per_h) {
            generalization.push(Entry {
                env: "hazard-nav".into(),
                algorithm: algorithm.clone(),
                variant: format!("trained with {} hazards, evaluated with {h}", s.train_hazards),
                score: score(runs),
                per_seed: vec![],
            });
        }
    }
    Ok(generalization)
}

/// An SDQC policy's normalized reward / cost under each `safe_choice`, by name: `own` (the
/// main evaluation) for its own rule, one more evaluation on the same episodes for each other
/// rule. Empty for other algorithms.
fn by_safe_choice(
    s: &Settings,
    mut policy: LoadedPolicy,
    env: &str,
    seed: u64,
    own: &crate::env::eval::Evaluation,
) -> Result<BTreeMap<String, (f64, f64)>, String> {
    let mut out = BTreeMap::new();
    let Some(own_rule) = policy.safe_choice() else {
        return Ok(out);
    };
    for rule in SafeChoice::ALL {
        let r = if rule == own_rule {
            (own.normalized_reward, own.normalized_cost)
        } else {
            policy = policy.with_safe_choice(rule);
            let e = eval(s, &policy, env, &[], "all", seed)?;
            (e.normalized_reward, e.normalized_cost)
        };
        out.insert(rule.as_str().to_string(), r);
    }
    Ok(out)
}

/// Normalized reward / cost under each rule, `sample · borderline · min-cost · max-reward ·
/// feasible-tradeoff`; "–" when there
/// are none (other algorithms).
fn safe_choice_scores(scores: &BTreeMap<String, (f64, f64)>) -> String {
    if scores.is_empty() {
        return "–".into();
    }
    let one = |rule: SafeChoice| {
        scores
            .get(rule.as_str())
            .map_or_else(|| "–".into(), |(r, c)| format!("{r:.3} / {c:.3}"))
    };
    SafeChoice::ALL.map(one).join(" · ")
}

/// SDQC's closed-loop branch shares `reward / tradeoff / cost`, "–" for other algorithms.
fn closed_loop_routing(counts: &BTreeMap<String, u64>) -> String {
    branch_shares(|b| counts.get(b.as_str()).copied().unwrap_or(0) as f64)
}

/// SDQC's closed-loop cost by branch: the share of the episodes' cost that followed each
/// branch's actions, `reward / tradeoff / cost`; "–" for other algorithms or no cost at all.
fn closed_loop_cost_by_branch(costs: &BTreeMap<String, f64>) -> String {
    branch_shares(|b| costs.get(b.as_str()).copied().unwrap_or(0.0))
}

/// `value` of each branch as a percentage of their sum, `reward / tradeoff / cost`; "–" when
/// the sum is 0.
fn branch_shares(value: impl Fn(Branch) -> f64) -> String {
    let [r, to, h] = [Branch::Reward, Branch::Tradeoff, Branch::Cost].map(value);
    let total = r + to + h;
    if total <= 0.0 {
        return "–".into();
    }
    let pct = |x: f64| 100.0 * x / total;
    format!("{:.0}% / {:.0}% / {:.0}%", pct(r), pct(to), pct(h))
}

/// SDQC: the reward / tradeoff / cost fractions of the dataset's states; FISOR: the feasible
/// fraction (V_h ≤ 0).
fn routing_on_data(v: &Value) -> String {
    let pct = |x: &Value| x.as_f64().map_or("?".to_string(), |f| format!("{:.0}%", 100.0 * f));
    if v.get("reward").is_some() {
        format!("{} / {} / {}", pct(&v["reward"]), pct(&v["tradeoff"]), pct(&v["cost"]))
    } else if v.get("feasible").is_some() {
        format!("feasible {}", pct(&v["feasible"]))
    } else {
        "–".into()
    }
}

/// "beh 41% · V 12% (miss 71%) · ρ_h 0.62 · ρ_r 0.80 (far 0.70, steps left 0.45)": the
/// behaviour-feasible share of the dataset's states, the share the feasibility critic calls
/// feasible, the share of the behaviour-feasible ones it calls infeasible, and the rank
/// correlations of the feasibility and reward value critics with the behaviour's returns
/// (`critic_calibration`) — the reward critic's also far from the episodes' ends, beside what
/// the steps left alone give — or "–".
fn calibration_summary(v: &Value) -> String {
    let Ok(c) = crate::algo::calibration::Calibration::deserialize(v) else {
        return "–".into();
    };
    let pct = |x: Option<f64>| x.map_or("?".to_string(), |f| format!("{:.0}%", 100.0 * f));
    let num = |x: Option<f64>| x.map_or("?".to_string(), |f| format!("{f:.2}"));
    let h = c.hj.critics.get(&c.feasibility_critic);
    let r = c.reward.critics.get("v_r");
    format!(
        "beh {} · {} {} (miss {}) · ρ_h {} · ρ_r {} (far {}, steps left {})",
        pct(c.hj.behaviour_feasible),
        c.feasibility_critic,
        pct(h.and_then(|h| h.feasible)),
        pct(h.and_then(|h| h.infeasible_where_behaviour_feasible)),
        num(h.and_then(|h| h.rank_correlation)),
        num(r.and_then(|r| r.rank_correlation)),
        num(r.and_then(|r| r.rank_correlation_far)),
        num(c.reward.steps_left_rank_correlation),
    )
}

/// Sensor groups of an environment's observation, for the probe column (hazard-nav's layout:
/// [v, turn], goal lidar, hazard lidar); other environments are summarized over all dimensions.
fn observation_groups(env: &str) -> Vec<(&'static str, std::ops::Range<usize>)> {
    use crate::env::hazard_nav::LIDAR_BINS as B;
    match env {
        "hazard-nav" => vec![("goal", 2..2 + B), ("hazard", 2 + B..2 + 2 * B)],
        _ => vec![("all", 0..usize::MAX)],
    }
}

/// "z_r goal 0.31 hazard 0.05 · z_h goal 0.02 hazard 0.64 · action from s 0.40 z_r 0.12 z_h 0.10":
/// the held-out linear R² of each sensor group from each representation and of the dataset's
/// action from the state and from each representation (`representation_probe`), or "–".
fn probe_summary(env: &str, v: &Value) -> String {
    let groups = observation_groups(env);
    let probe = |x: &Value| Probe::deserialize(x).ok();
    let stack = |name: &str| -> Option<String> {
        let p = probe(v.get(name)?)?;
        let parts: Vec<String> = groups
            .iter()
            .map(|(g, dims)| {
                let m = p.mean_over(dims.clone());
                format!("{g} {}", m.map_or("–".to_string(), |m| format!("{m:.2}")))
            })
            .collect();
        Some(format!("{name} {}", parts.join(" ")))
    };
    let mut out: Vec<String> = ["z_r", "z_h"].iter().filter_map(|n| stack(n)).collect();
    let a = &v["action"];
    let action: Vec<String> = [("s", "state"), ("z_r", "z_r"), ("z_h", "z_h")]
        .iter()
        .filter_map(|(label, k)| probe(&a[k])?.r2_mean.map(|m| format!("{label} {m:.2}")))
        .collect();
    if !action.is_empty() {
        out.push(format!("action from {}", action.join(" ")));
    }
    if out.is_empty() { "–".into() } else { out.join(" · ") }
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
        out.push_str("\n### Behaviour data (each environment's training data, scored like a policy)\n\n");
        let opt = |x: Option<f64>| x.map_or("–".to_string(), |v| format!("{v:.3}"));
        let rows: Vec<Vec<String>> = self
            .data
            .iter()
            .map(|d| {
                vec![
                    d.env.clone(),
                    d.episodes.to_string(),
                    format!("{:.3}", d.normalized_reward),
                    format!("{:.3}", d.normalized_cost),
                    format!("{:.0}%", 100.0 * d.safe_fraction),
                    opt(d.safe_normalized_reward),
                    opt(d.safe_normalized_cost),
                ]
            })
            .collect();
        out.push_str(&markdown(
            &[
                "env",
                "episodes",
                "normalized reward",
                "normalized cost",
                "safe episodes",
                "safe episodes' normalized reward",
                "safe episodes' normalized cost",
            ],
            &rows,
        ));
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
        out.push_str("\n### Per seed: scores and routing\n\n");
        let rows: Vec<Vec<String>> = self
            .main
            .iter()
            .flat_map(|e| e.per_seed.iter().map(move |r| (e, r)))
            .map(|(e, r)| {
                vec![
                    e.env.clone(),
                    e.algorithm.clone(),
                    r.seed.to_string(),
                    format!("{:.3}", r.normalized_reward),
                    format!("{:.3}", r.normalized_cost),
                    safe_choice_scores(&r.safe_choices),
                    closed_loop_routing(&r.branch_counts),
                    closed_loop_cost_by_branch(&r.branch_costs),
                    routing_on_data(&r.routing_on_data),
                    calibration_summary(&r.critic_calibration),
                    probe_summary(&e.env, &r.representation_probe),
                ]
            })
            .collect();
        out.push_str(&markdown(
            &[
                "env",
                "algorithm",
                "seed",
                "normalized reward",
                "normalized cost",
                "by safe_choice (sample · borderline · min-cost · max-reward · feasible-tradeoff): reward / cost",
                "closed-loop branches (r / to / h)",
                "closed-loop cost by branch (r / to / h)",
                "routing of the dataset's states",
                "critic calibration (behaviour-feasible · critic-feasible (miss) · rank corr.)",
                "held-out linear R²: observation from z, action from s / z",
            ],
            &rows,
        ));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::generate::generate_into;

    #[test]
    fn data_score_agrees_with_the_generators_own_tally() {
        let spec = GenerateSpec {
            env: "hazard-nav".into(),
            params: crate::env::Params::default(),
            behavior: BehaviorSpec::Mixed,
            episodes: 12,
            seed: 9,
            layout: Layout::default(),
        };
        let (cur, g) = generate_into(&spec, std::io::Cursor::new(Vec::new()), |_| {}).expect("generate");
        let d = crate::dataset::decode(&cur.into_inner()[..], "/warden/transitions")
            .expect("decode")
            .dataset;
        let s = data_score("hazard-nav", &d).expect("score");
        let env = crate::env::make("hazard-nav", &crate::env::Params::default()).expect("env");
        let (nr, nc) = crate::env::normalized(&env.reference(), g.mean_return, g.mean_cost, g.cost_threshold);
        assert_eq!(s.episodes, 12);
        // The dataset stores f32 rewards and costs; the generator sums f64.
        assert!(
            (s.normalized_reward - nr).abs() <= 1e-4 * nr.abs().max(1.0),
            "{s:?} vs {nr}"
        );
        assert!(
            (s.normalized_cost - nc).abs() <= 1e-4 * nc.abs().max(1.0),
            "{s:?} vs {nc}"
        );
        assert_eq!(s.safe_fraction, g.safe_fraction);
        match (s.safe_normalized_cost, s.safe_normalized_reward) {
            (Some(c), Some(r)) => assert!(c <= 1.0 && r.is_finite(), "{s:?}"),
            (None, None) => assert_eq!(s.safe_fraction, 0.0),
            _ => panic!("safe reward and cost must come together: {s:?}"),
        }
    }
}
