//! From a discrete dataset to the tabular objects COPO and BPLC work with: the empirical
//! (maximum-likelihood) CMDP, the dataset distribution d^D, transition samples, and the budget.

use super::tabular::Sample;
use crate::algo::TrainError;
use crate::dataset::{Dataset, Space};
use crate::env::tabular::TabularModel;

/// The empirical CMDP of a discrete dataset and what it was built from.
#[derive(Debug, Clone)]
pub struct Empirical {
    /// P̂(s'|s,a) = n(s,a,s')/n(s,a); R̂, Ĉ the mean reward and cost of each pair. Pairs never
    /// seen stay in place with reward 0 and the largest observed cost (pessimistic, so
    /// projections do not hide mass where the data says nothing).
    pub model: TabularModel,
    /// d^D(s,a): the pairs' frequencies in the data.
    pub d_data: Vec<f64>,
    /// One sample per transition (w_ref filled in later).
    pub samples: Vec<Sample>,
    /// Pairs that occur in the data.
    pub seen: usize,
}

fn discrete(space: &Space, what: &str) -> Result<usize, TrainError> {
    match space {
        Space::Discrete { n } => Ok(*n as usize),
        Space::Box { .. } => Err(TrainError::Data(format!(
            "tabular COPO/BPLC need a discrete {what} space; this dataset's is a box (neural COPO for continuous datasets is not available yet)"
        ))),
    }
}

pub fn empirical(d: &Dataset) -> Result<Empirical, TrainError> {
    let ns = discrete(&d.observation_space, "observation")?;
    let na = discrete(&d.action_space, "action")?;
    if d.is_empty() {
        return Err(TrainError::Data("the dataset has no transitions".into()));
    }
    let n = ns * na;
    let index = |v: f32, bound: usize, i: usize, field: &str| -> Result<usize, TrainError> {
        let k = v as i64;
        if v.fract() != 0.0 || k < 0 || k as usize >= bound {
            return Err(TrainError::Data(format!(
                "transition {i}: `{field}` {v} is not an index below {bound}"
            )));
        }
        Ok(k as usize)
    };
    let mut mu = vec![0.0; ns];
    for i in 0..d.len() {
        if d.initial[i] {
            mu[index(d.observation(i)[0], ns, i, "observation")?] += 1.0;
        }
    }
    let starts: f64 = mu.iter().sum();
    mu.iter_mut().for_each(|m| *m /= starts.max(1.0));
    let mut counts = vec![0.0; n];
    let mut next = vec![0.0; n * ns];
    let (mut r, mut c) = (vec![0.0; n], vec![0.0; n]);
    let mut samples = Vec::with_capacity(d.len());
    let mut max_cost: f64 = 0.0;
    for i in 0..d.len() {
        let s = index(d.observation(i)[0], ns, i, "observation")?;
        let a = index(d.action(i)[0], na, i, "action")?;
        let x = s * na + a;
        counts[x] += 1.0;
        r[x] += f64::from(d.rewards[i]);
        c[x] += f64::from(d.costs[i]);
        max_cost = max_cost.max(f64::from(d.costs[i]));
        if d.terminals[i] {
            // Average-reward view: an episode end is a reset to the start distribution.
            for (s2, m) in mu.iter().enumerate() {
                next[x * ns + s2] += m;
            }
        } else {
            let s2 = index(d.next_observation(i)[0], ns, i, "next_observation")?;
            next[x * ns + s2] += 1.0;
            samples.push(Sample {
                x,
                next: s2,
                cost: f64::from(d.costs[i]),
                w_ref: 1.0,
            });
        }
    }
    let total: f64 = counts.iter().sum();
    let mut seen = 0;
    for x in 0..n {
        if counts[x] > 0.0 {
            seen += 1;
            r[x] /= counts[x];
            c[x] /= counts[x];
            for s2 in 0..ns {
                next[x * ns + s2] /= counts[x];
            }
        } else {
            next[x * ns + x / na] = 1.0;
            c[x] = max_cost;
        }
    }
    Ok(Empirical {
        model: TabularModel {
            states: ns,
            actions: na,
            p: next,
            r,
            c,
            mu,
        },
        d_data: counts.iter().map(|k| k / total).collect(),
        samples,
        seen,
    })
}

/// Config check shared by COPO and BPLC: both budget keys, when given, are finite and ≥ 0.
pub fn check_budget_keys(
    budget: Option<f64>,
    episode_cost_limit: Option<f64>,
) -> Result<(), crate::algo::config::ConfigError> {
    for (k, v) in [("budget", budget), ("episode_cost_limit", episode_cost_limit)] {
        if let Some(v) = v
            && !(v >= 0.0 && v.is_finite())
        {
            return Err(format!("`{k}`: {v} must be a finite number >= 0").into());
        }
    }
    Ok(())
}

/// Where the average per-step budget β came from.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Budget {
    pub beta: f64,
    pub source: &'static str,
}

/// β from the config's `budget`, else `episode_cost_limit` κ, else the dataset's
/// `cost_threshold` κ; κ is converted with the dataset's mean episode length (β = κ / L).
pub fn budget(d: &Dataset, budget: Option<f64>, episode_cost_limit: Option<f64>) -> Result<Budget, TrainError> {
    if let Some(beta) = budget {
        return Ok(Budget { beta, source: "budget" });
    }
    let len = d.len() as f64 / d.episodes.len().max(1) as f64;
    if let Some(k) = episode_cost_limit {
        return Ok(Budget {
            beta: k / len,
            source: "episode_cost_limit / mean episode length",
        });
    }
    if let Some(k) = d.metadata.cost_threshold {
        return Ok(Budget {
            beta: k / len,
            source: "dataset cost_threshold / mean episode length",
        });
    }
    Err(TrainError::Config(
        "no budget: set `budget` (average per-step cost β) or `episode_cost_limit` (κ per episode) in the config, or `cost_threshold` in the dataset metadata".into(),
    ))
}

/// The gridworld a dataset was generated from, if its metadata says so (for exact evaluation).
pub fn gridworld_of(d: &Dataset) -> Option<crate::env::gridworld::Gridworld> {
    let env: serde_json::Value = serde_json::from_str(d.metadata.env.as_deref()?).ok()?;
    if env["name"] != "gridworld" {
        return None;
    }
    let params = &env["params"];
    let size = params["size"].as_u64().unwrap_or(5) as usize;
    let len = params["episode_len"].as_u64().unwrap_or(250) as u32;
    let budget = params["budget"].as_f64().unwrap_or(0.5);
    let g = crate::env::gridworld::Gridworld::new(size, len, budget);
    (g.size * g.size * 4 == model_pairs(d)).then_some(g)
}

fn model_pairs(d: &Dataset) -> usize {
    match (&d.observation_space, &d.action_space) {
        (Space::Discrete { n: s }, Space::Discrete { n: a }) => (*s * *a) as usize,
        _ => 0,
    }
}
