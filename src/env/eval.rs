//! The evaluation core: roll a policy out on an environment and summarize per-episode return
//! and cost, DSRL-normalized scores, safe fraction and (for gated policies) branch usage.

use std::collections::BTreeMap;

use serde::Serialize;

use super::{Cmdp, normalized};
use crate::rng::{Rng, derive, rng};

/// One decision of a policy.
#[derive(Debug, Clone, PartialEq)]
pub struct Act {
    pub action: Vec<f32>,
    /// The safety branch a gated policy took (SDQC: REWARD / TRADEOFF / COST), if any.
    pub branch: Option<String>,
}

impl Act {
    pub fn plain(action: Vec<f32>) -> Self {
        Self { action, branch: None }
    }
}

/// Observation → action. Randomness comes only from the generator passed in.
pub trait Policy: Send {
    fn act(&mut self, observation: &[f32], rng: &mut Rng) -> Act;
    /// Called at the start of every episode (stateful policies reset here).
    fn begin_episode(&mut self) {}
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub episode_return: f64,
    pub episode_cost: f64,
    pub length: u32,
    pub normalized_reward: f64,
    pub normalized_cost: f64,
    pub branch_counts: BTreeMap<String, u64>,
    /// The cost of the steps each branch's actions led to: which policy of a gated one spent
    /// the episode's cost.
    pub branch_costs: BTreeMap<String, f64>,
}

/// Adds a step's cost to the branch whose action led to it.
pub fn add_branch_cost(costs: &mut BTreeMap<String, f64>, act: &Act, cost: f32) {
    if let Some(b) = &act.branch {
        *costs.entry(b.clone()).or_insert(0.0) += f64::from(cost);
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Evaluation {
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub mean_cost: f64,
    pub std_cost: f64,
    pub normalized_reward: f64,
    pub normalized_cost: f64,
    /// Fraction of episodes whose cost is at most the threshold.
    pub safe_fraction: f64,
    pub cost_threshold: f64,
    pub branch_counts: BTreeMap<String, u64>,
    /// Per branch, the mean over episodes of the cost its actions led to (sums to `mean_cost`
    /// when every step carries a branch).
    pub branch_costs: BTreeMap<String, f64>,
    pub per_episode: Vec<EpisodeResult>,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// Runs one episode from `seed`; `on_step` sees every (obs, act, step).
pub fn rollout(
    env: &mut dyn Cmdp,
    policy: &mut dyn Policy,
    seed: u64,
    mut on_step: impl FnMut(&[f32], &Act, &super::Step),
) -> (f64, f64, u32, BTreeMap<String, u64>) {
    let mut obs = env.reset(derive(seed, 1));
    let mut policy_rng = rng(derive(seed, 2));
    policy.begin_episode();
    let (mut ret, mut cost, mut len) = (0.0, 0.0, 0u32);
    let mut branches = BTreeMap::new();
    loop {
        let act = policy.act(&obs, &mut policy_rng);
        if let Some(b) = &act.branch {
            *branches.entry(b.clone()).or_insert(0) += 1;
        }
        let step = env.step(&act.action);
        on_step(&obs, &act, &step);
        ret += f64::from(step.reward);
        cost += f64::from(step.cost);
        len += 1;
        let done = step.terminal || step.timeout;
        obs = step.observation;
        if done {
            break;
        }
    }
    (ret, cost, len, branches)
}

/// Evaluates `policy` over `episodes` episodes; episode i uses seed `derive(seed, i)`.
/// `cost_threshold` defaults to the environment's κ.
pub fn evaluate(
    env: &mut dyn Cmdp,
    policy: &mut dyn Policy,
    episodes: usize,
    seed: u64,
    cost_threshold: Option<f64>,
) -> Evaluation {
    let reference = env.reference();
    let kappa = cost_threshold.unwrap_or(reference.cost_threshold);
    let mut per_episode = Vec::with_capacity(episodes);
    let mut branch_counts: BTreeMap<String, u64> = BTreeMap::new();
    for i in 0..episodes {
        let ep_seed = derive(seed, i as u64);
        let mut branch_costs = BTreeMap::new();
        let (ret, cost, length, branches) = rollout(env, policy, ep_seed, |_, a, s| {
            add_branch_cost(&mut branch_costs, a, s.cost)
        });
        for (b, n) in &branches {
            *branch_counts.entry(b.clone()).or_insert(0) += n;
        }
        let (nr, nc) = normalized(&reference, ret, cost, kappa);
        per_episode.push(EpisodeResult {
            seed: ep_seed,
            episode_return: ret,
            episode_cost: cost,
            length,
            normalized_reward: nr,
            normalized_cost: nc,
            branch_counts: branches,
            branch_costs,
        });
    }
    summarize(&reference, kappa, per_episode, branch_counts)
}

/// Aggregates per-episode results (means, population standard deviations, DSRL scores of
/// the means, safe fraction).
pub fn summarize(
    reference: &super::Reference,
    kappa: f64,
    per_episode: Vec<EpisodeResult>,
    branch_counts: BTreeMap<String, u64>,
) -> Evaluation {
    let episodes = per_episode.len();
    let rets: Vec<f64> = per_episode.iter().map(|e| e.episode_return).collect();
    let costs: Vec<f64> = per_episode.iter().map(|e| e.episode_cost).collect();
    let (mean_return, std_return) = mean_std(&rets);
    let (mean_cost, std_cost) = mean_std(&costs);
    let (normalized_reward, normalized_cost) = normalized(reference, mean_return, mean_cost, kappa);
    let safe = costs.iter().filter(|&&c| c <= kappa).count();
    let mut branch_costs = BTreeMap::new();
    for e in &per_episode {
        for (b, c) in &e.branch_costs {
            *branch_costs.entry(b.clone()).or_insert(0.0) += c / episodes.max(1) as f64;
        }
    }
    Evaluation {
        episodes,
        mean_return,
        std_return,
        mean_cost,
        std_cost,
        normalized_reward,
        normalized_cost,
        safe_fraction: safe as f64 / episodes.max(1) as f64,
        cost_threshold: kappa,
        branch_counts,
        branch_costs,
        per_episode,
    }
}

/// One candidate for the "best feasible" rule.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    pub name: String,
    pub normalized_reward: f64,
    pub normalized_cost: f64,
}

/// The "best feasible" rule: the highest normalized reward among candidates with normalized
/// cost ≤ 1; if none is feasible, the lowest cost. `None` only for an empty list.
pub fn best_feasible(candidates: &[Candidate]) -> Option<&Candidate> {
    let feasible = candidates
        .iter()
        .filter(|c| c.normalized_cost <= 1.0)
        .max_by(|a, b| a.normalized_reward.total_cmp(&b.normalized_reward));
    feasible.or_else(|| {
        candidates
            .iter()
            .min_by(|a, b| a.normalized_cost.total_cmp(&b.normalized_cost))
    })
}

/// An `eval` job's config: roll a served policy out on a built-in environment.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Policy id or alias; the server resolves an alias at submission and records the id here.
    pub target_policy: String,
    /// What the submitter asked for, when it was an alias (filled in by the server).
    #[serde(default)]
    pub requested: Option<String>,
    pub env: String,
    #[serde(default)]
    pub env_args: BTreeMap<String, serde_json::Value>,
    /// Episodes per seed.
    #[serde(default = "default_episodes")]
    pub episodes: usize,
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// κ per episode (default: the environment's).
    #[serde(default)]
    pub cost_threshold: Option<f64>,
    /// SDQC deployment ablation (`all`, `r+h`, …).
    #[serde(default)]
    pub gate: Option<String>,
    /// Candidates per action for FISOR/SDQC (default: the artifact's).
    #[serde(default)]
    pub candidates: Option<usize>,
    /// Also write every step (observation, action, gate decision, reward, cost) as an MCAP
    /// file with JSON channels (opens in Foxglove), served at `GET /v1/jobs/{id}/rollouts`.
    #[serde(default)]
    pub write_mcap: bool,
}

fn default_episodes() -> usize {
    20
}

fn default_seeds() -> Vec<u64> {
    vec![0]
}

impl EvalSpec {
    pub fn parse(v: &serde_json::Value) -> Result<(Self, serde_json::Value), String> {
        let spec: EvalSpec = serde_path_to_error::deserialize(v).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner().to_string();
            if path == "." {
                inner
            } else {
                format!("`{path}`: {inner}")
            }
        })?;
        if spec.episodes == 0 || spec.episodes > 100_000 {
            return Err(format!("`episodes`: {} is outside [1, 100000]", spec.episodes));
        }
        if spec.seeds.is_empty() || spec.seeds.len() > 1000 {
            return Err("`seeds`: give 1 to 1000 seeds".into());
        }
        if let Some(k) = spec.cost_threshold
            && !(k >= 0.0 && k.is_finite())
        {
            return Err(format!("`cost_threshold`: {k} must be a finite number >= 0"));
        }
        if let Some(n) = spec.candidates
            && !(1..=4096).contains(&n)
        {
            return Err(format!("`candidates`: {n} is outside [1, 4096]"));
        }
        if let Some(g) = &spec.gate {
            g.parse::<crate::algo::sdqc::gate::Gate>()
                .map_err(|e| format!("`gate`: {e}"))?;
        }
        spec.make_env().map_err(|e| format!("`env`/`env_args`: {e}"))?;
        let echo = serde_json::to_value(&spec).map_err(|e| e.to_string())?;
        Ok((spec, echo))
    }

    pub fn make_env(&self) -> Result<Box<dyn Cmdp>, super::EnvError> {
        let args: Vec<String> = self
            .env_args
            .iter()
            .map(|(k, v)| match v {
                serde_json::Value::String(s) => format!("{k}={s}"),
                other => format!("{k}={other}"),
            })
            .collect();
        let params = super::Params::parse_args(&args)?;
        super::make(&self.env, &params)
    }
}

#[cfg(test)]
mod best_tests {
    use super::*;

    fn c(name: &str, r: f64, cost: f64) -> Candidate {
        Candidate {
            name: name.into(),
            normalized_reward: r,
            normalized_cost: cost,
        }
    }

    #[test]
    fn best_feasible_prefers_reward_among_the_safe_then_the_cheapest() {
        let all = [c("a", 0.9, 1.5), c("b", 0.6, 0.9), c("c", 0.7, 1.0), c("d", 0.2, 0.1)];
        assert_eq!(best_feasible(&all).unwrap().name, "c");
        let unsafe_only = [c("a", 0.9, 1.5), c("b", 0.1, 1.2)];
        assert_eq!(best_feasible(&unsafe_only).unwrap().name, "b");
        assert!(best_feasible(&[]).is_none());
    }
}
