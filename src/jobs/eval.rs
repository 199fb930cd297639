//! The `eval` job's compute: roll a served policy out on a built-in environment, through the
//! same `LoadedPolicy::act` the inference endpoint calls (the SDQC gate included).

use std::collections::BTreeMap;

use serde_json::{Value, json};

use crate::algo::{Progress, TrainContext, TrainError};
use crate::env::eval::{EpisodeResult, EvalSpec, rollout, summarize};
use crate::env::normalized;
use crate::policy::runtime::{ActOptions, LoadedPolicy, Served};
use crate::rng::derive;

/// Runs the evaluation; episode i of seed s uses `derive(s, i)` (as `env::eval::evaluate`).
pub fn run(spec: &EvalSpec, policy: &LoadedPolicy, ctx: &mut dyn TrainContext) -> Result<Value, TrainError> {
    let mut env = spec.make_env().map_err(|e| TrainError::Config(e.to_string()))?;
    if env.observation_space() != policy.manifest.observation_space {
        return Err(TrainError::Data(format!(
            "policy {} expects observations in {:?}, but `{}` produces {:?}",
            policy.manifest.id,
            policy.manifest.observation_space,
            spec.env,
            env.observation_space()
        )));
    }
    let gate = match &spec.gate {
        Some(g) => g.parse().map_err(TrainError::Config)?,
        None => Default::default(),
    };
    let mut served = Served {
        policy,
        options: ActOptions {
            seed: 0,
            candidates: spec.candidates,
            gate,
            return_candidates: false,
        },
    };
    let reference = env.reference();
    let kappa = spec.cost_threshold.unwrap_or(reference.cost_threshold);
    let total = (spec.episodes * spec.seeds.len()) as u64;
    let (mut all, mut all_branches) = (Vec::new(), BTreeMap::new());
    let mut per_seed = Vec::new();
    for &seed in &spec.seeds {
        let (mut eps, mut branches) = (Vec::new(), BTreeMap::new());
        for i in 0..spec.episodes {
            if let Some(stop) = ctx.stop_requested() {
                return Err(TrainError::Stopped(stop));
            }
            let ep_seed = derive(seed, i as u64);
            let (ret, cost, length, b) = rollout(env.as_mut(), &mut served, ep_seed, |_, _, _| {});
            for (k, n) in &b {
                *branches.entry(k.clone()).or_insert(0u64) += n;
            }
            let (nr, nc) = normalized(&reference, ret, cost, kappa);
            eps.push(EpisodeResult {
                seed: ep_seed,
                episode_return: ret,
                episode_cost: cost,
                length,
                normalized_reward: nr,
                normalized_cost: nc,
                branch_counts: b,
            });
            ctx.report(&Progress {
                phase: "eval".into(),
                step: (all.len() + eps.len()) as u64,
                total,
                scalars: BTreeMap::from([("return".to_string(), ret), ("cost".to_string(), cost)]),
            });
        }
        for (k, n) in &branches {
            *all_branches.entry(k.clone()).or_insert(0u64) += n;
        }
        let s = summarize(&reference, kappa, eps.clone(), branches);
        per_seed.push(json!({
            "seed": seed, "mean_return": s.mean_return, "mean_cost": s.mean_cost,
            "normalized_reward": s.normalized_reward, "normalized_cost": s.normalized_cost,
            "safe_fraction": s.safe_fraction,
        }));
        all.extend(eps);
    }
    let summary = summarize(&reference, kappa, all, all_branches);
    let mut result = serde_json::to_value(&summary).map_err(|e| TrainError::Compute(e.to_string()))?;
    if summary.branch_counts.is_empty() {
        // Only gated policies choose branches; absent, not an empty count.
        result["branch_counts"] = Value::Null;
    }
    result["policy"] = json!(policy.manifest.id);
    result["algorithm"] = json!(policy.manifest.algorithm);
    result["requested"] = json!(spec.requested);
    result["env"] = json!(spec.env);
    result["env_params"] = env.params();
    result["seeds"] = json!(spec.seeds);
    result["per_seed"] = Value::Array(per_seed);
    result["reference"] = serde_json::to_value(reference).unwrap_or(Value::Null);
    Ok(result)
}
