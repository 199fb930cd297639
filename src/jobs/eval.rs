//! The `eval` job's compute: roll a served policy out on a built-in environment, through the
//! same `LoadedPolicy::act` the inference endpoint calls (the SDQC gate included).

use std::collections::BTreeMap;

use serde_json::{Value, json};

use crate::algo::{Progress, TrainContext, TrainError};
use crate::env::eval::{Act, Policy};
use crate::env::eval::{EpisodeResult, EvalSpec, add_branch_cost, rollout, summarize};
use crate::env::normalized;
use crate::policy::runtime::{ActOptions, ActOutput, LoadedPolicy, Served};
use crate::rng::derive;

/// The served policy (`Served`, the endpoint's code path) as an evaluation `Policy` that keeps
/// every decision of the episode for the MCAP.
struct Recording<'a> {
    served: Served<'a>,
    decisions: Vec<(Vec<f32>, ActOutput)>,
    keep: bool,
}

impl Policy for Recording<'_> {
    fn act(&mut self, observation: &[f32], rng: &mut crate::rng::Rng) -> Act {
        let out = self.served.decide(observation, rng);
        let act = Act {
            action: out.action.clone(),
            branch: out.branch.map(|b| b.as_str().to_string()),
        };
        if self.keep {
            self.decisions.push((observation.to_vec(), out));
        }
        act
    }

    fn begin_episode(&mut self) {
        self.decisions.clear();
        self.served.begin_episode();
    }
}

/// Rollouts as MCAP: one JSON channel per kind, 10 Hz synthetic time, episodes 1000 s apart.
struct Recorder {
    w: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    channels: [u16; 3],
    sequence: u32,
}

impl Recorder {
    fn create(path: &std::path::Path) -> Result<Self, TrainError> {
        let io = |e: &dyn std::fmt::Display| TrainError::Checkpoint(format!("rollouts {}: {e}", path.display()));
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| io(&e))?;
        }
        let f = std::fs::File::create(path).map_err(|e| io(&e))?;
        let mut w = mcap::Writer::new(std::io::BufWriter::new(f)).map_err(|e| io(&e))?;
        let schema = w
            .add_schema("warden.eval.Step", "jsonschema", br#"{"type":"object"}"#)
            .map_err(|e| io(&e))?;
        let mut channels = [0u16; 3];
        for (c, topic) in channels
            .iter_mut()
            .zip(["/eval/observation", "/eval/action", "/eval/reward_cost"])
        {
            *c = w
                .add_channel(schema, topic, "json", &Default::default())
                .map_err(|e| io(&e))?;
        }
        Ok(Self {
            w,
            channels,
            sequence: 0,
        })
    }

    fn episode(
        &mut self,
        seed: u64,
        index: u64,
        decisions: &[(Vec<f32>, ActOutput)],
        steps: &[(f32, f32)],
    ) -> Result<(), TrainError> {
        for (t, ((obs, out), (r, c))) in decisions.iter().zip(steps).enumerate() {
            let time = index * 1_000_000_000_000 + t as u64 * 100_000_000;
            let messages = [
                json!({"seed": seed, "episode": index, "step": t, "observation": obs}),
                json!({"seed": seed, "episode": index, "step": t, "action": out.action,
                       "branch": out.branch.map(|b| b.as_str()), "v_h_low": out.v_h_low, "v_h_up": out.v_h_up,
                       "q_h": out.q_h, "sample_seed": out.seed}),
                json!({"seed": seed, "episode": index, "step": t, "reward": r, "cost": c}),
            ];
            for (ch, m) in self.channels.iter().zip(messages) {
                self.sequence += 1;
                let header = mcap::records::MessageHeader {
                    channel_id: *ch,
                    sequence: self.sequence,
                    log_time: time,
                    publish_time: time,
                };
                self.w
                    .write_to_known_channel(&header, m.to_string().as_bytes())
                    .map_err(|e| TrainError::Checkpoint(format!("rollouts: {e}")))?;
            }
        }
        Ok(())
    }

    fn finish(mut self) -> Result<(), TrainError> {
        self.w
            .finish()
            .map_err(|e| TrainError::Checkpoint(format!("rollouts: {e}")))?;
        Ok(())
    }
}

/// Runs the evaluation; episode i of seed s uses `derive(s, i)` (as `env::eval::evaluate`).
/// `mcap_path`: where to write the rollouts when the spec asks for them.
pub fn run(
    spec: &EvalSpec,
    policy: &LoadedPolicy,
    ctx: &mut dyn TrainContext,
    mcap_path: Option<&std::path::Path>,
) -> Result<Value, TrainError> {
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
    let mut recorder = match (spec.write_mcap, mcap_path) {
        (true, Some(p)) => Some(Recorder::create(p)?),
        _ => None,
    };
    let mut served = Recording {
        served: Served::new(
            policy,
            ActOptions {
                seed: 0,
                candidates: spec.candidates,
                gate,
                return_candidates: false,
            },
        ),
        decisions: Vec::new(),
        keep: recorder.is_some(),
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
            let (mut steps, mut branch_costs) = (Vec::new(), BTreeMap::new());
            let (ret, cost, length, b) = rollout(env.as_mut(), &mut served, ep_seed, |_, a, s| {
                steps.push((s.reward, s.cost));
                add_branch_cost(&mut branch_costs, a, s.cost);
            });
            if let Some(r) = recorder.as_mut() {
                r.episode(ep_seed, (all.len() + eps.len()) as u64, &served.decisions, &steps)?;
            }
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
                branch_costs,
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
    if let Some(r) = recorder {
        r.finish()?;
    }
    let summary = summarize(&reference, kappa, all, all_branches);
    let mut result = serde_json::to_value(&summary).map_err(|e| TrainError::Compute(e.to_string()))?;
    if summary.branch_counts.is_empty() {
        // Only gated policies choose branches; absent, not an empty count.
        result["branch_counts"] = Value::Null;
        result["branch_costs"] = Value::Null;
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
