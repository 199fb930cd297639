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
        let (ret, cost, length, branches) = rollout(env, policy, ep_seed, |_, _, _| {});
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
        });
    }
    let rets: Vec<f64> = per_episode.iter().map(|e| e.episode_return).collect();
    let costs: Vec<f64> = per_episode.iter().map(|e| e.episode_cost).collect();
    let (mean_return, std_return) = mean_std(&rets);
    let (mean_cost, std_cost) = mean_std(&costs);
    let (normalized_reward, normalized_cost) = normalized(&reference, mean_return, mean_cost, kappa);
    let safe = costs.iter().filter(|&&c| c <= kappa).count();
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
        per_episode,
    }
}
