//! Dataset generation: roll behaviour policies out on a built-in environment and write an
//! MCAP file that follows the dataset contract exactly (protobuf `warden.v1.Transition` on
//! `/warden/transitions`, the `warden.dataset` metadata record with spaces, environment,
//! threshold and reference returns). Each episode's behaviour parameters go to the side topic
//! `/warden/episodes` (JSON), which ingestion ignores and reports.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use super::behavior::{BehaviorSpec, policy_for};
use super::eval::rollout;
use super::{Cmdp, EnvError, Params, make};
use crate::dataset::Declared;
use crate::dataset::write::{Layout, TransitionWriter};
use crate::pb;
use crate::rng::{derive, rng};

/// Topic of the per-episode behaviour records.
pub const EPISODES_TOPIC: &str = "/warden/episodes";

#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("writing MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("writing {path}: {source}")]
    Io { path: String, source: std::io::Error },
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct GenerateSpec {
    pub env: String,
    pub params: Params,
    pub behavior: BehaviorSpec,
    pub episodes: u32,
    pub seed: u64,
    pub layout: Layout,
}

/// Totals of a generated dataset.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Generated {
    pub transitions: u64,
    pub episodes: u32,
    pub mean_return: f64,
    pub mean_cost: f64,
    /// Fraction of episodes whose cost is at most the threshold.
    pub safe_fraction: f64,
    pub cost_threshold: f64,
}

/// The metadata a generated file declares.
pub fn declared_for(env: &dyn Cmdp, spec: &GenerateSpec) -> Declared {
    let reference = env.reference();
    let mut extra = BTreeMap::new();
    extra.insert("generator".into(), format!("warden {}", env!("CARGO_PKG_VERSION")));
    extra.insert(
        "behavior".into(),
        serde_json::to_string(&spec.behavior).unwrap_or_default(),
    );
    extra.insert("seed".into(), spec.seed.to_string());
    Declared {
        observation_space: env.observation_space(),
        action_space: env.action_space(),
        env: Some(serde_json::json!({"name": env.name(), "params": env.params()}).to_string()),
        cost_threshold: Some(reference.cost_threshold),
        reward_min: Some(reference.reward_min),
        reward_max: Some(reference.reward_max),
        extra,
    }
}

/// Generates into any seekable writer; `progress(episodes_done)` after each episode.
/// Generates `spec` in memory and decodes it: the dataset exactly as an upload of the file
/// would give it (reports and benchmarks train on this).
pub fn generate_dataset(spec: &GenerateSpec) -> Result<crate::dataset::Dataset, String> {
    let (cur, _) = generate_into(spec, std::io::Cursor::new(Vec::new()), |_| {}).map_err(|e| e.to_string())?;
    crate::dataset::decode(&cur.into_inner()[..], "/warden/transitions")
        .map(|d| d.dataset)
        .map_err(|e| e.to_string())
}

pub fn generate_into<W: Write + Seek>(
    spec: &GenerateSpec,
    w: W,
    mut progress: impl FnMut(u32),
) -> Result<(W, Generated), GenerateError> {
    let mut env = make(&spec.env, &spec.params)?;
    let declared = declared_for(env.as_ref(), spec);
    let kappa = declared.cost_threshold.unwrap_or(f64::INFINITY);
    let mut writer = TransitionWriter::new(w, "/warden/transitions", &declared, spec.layout)?;
    let side = writer.side_channel(EPISODES_TOPIC, "json")?;
    let action_space = env.action_space();
    let (mut transitions, mut total_ret, mut total_cost, mut safe) = (0u64, 0.0, 0.0, 0u32);
    for i in 0..spec.episodes {
        let ep_seed = derive(spec.seed, u64::from(i));
        let behavior = spec.behavior.draw(&spec.env, &mut rng(derive(ep_seed, 3)));
        let mut policy = policy_for(env.as_ref(), &behavior)?;
        let mut step_no = 0u32;
        let mut failed: Option<mcap::McapError> = None;
        let (ret, cost, _, _) = rollout(env.as_mut(), policy.as_mut(), ep_seed, |obs, act, step| {
            if failed.is_some() {
                return;
            }
            let action = match &action_space {
                crate::dataset::Space::Box { low, high } => act
                    .action
                    .iter()
                    .zip(low.iter().zip(high))
                    .map(|(a, (l, h))| a.clamp(*l as f32, *h as f32))
                    .collect(),
                crate::dataset::Space::Discrete { .. } => act.action.clone(),
            };
            let t = pb::Transition {
                episode_id: u64::from(i),
                step: step_no,
                observation: obs.to_vec(),
                action,
                reward: step.reward,
                cost: step.cost,
                next_observation: step.observation.clone(),
                terminal: step.terminal,
                timeout: step.timeout && !step.terminal,
            };
            if let Err(e) = writer.write(&t) {
                failed = Some(e);
            }
            step_no += 1;
        });
        if let Some(e) = failed {
            return Err(e.into());
        }
        let info = serde_json::json!({
            "episode_id": i, "seed": ep_seed, "behavior": behavior.kind, "risk": behavior.risk,
            "noise": behavior.noise, "return": ret, "cost": cost, "length": step_no,
        });
        writer.write_raw(side, info.to_string().as_bytes())?;
        transitions += u64::from(step_no);
        total_ret += ret;
        total_cost += cost;
        if cost <= kappa {
            safe += 1;
        }
        progress(i + 1);
    }
    let n = f64::from(spec.episodes.max(1));
    let out = writer.finish()?;
    Ok((
        out,
        Generated {
            transitions,
            episodes: spec.episodes,
            mean_return: total_ret / n,
            mean_cost: total_cost / n,
            safe_fraction: f64::from(safe) / n,
            cost_threshold: kappa,
        },
    ))
}

/// Generates to `out` atomically: a temp file beside it, fsynced, then renamed.
pub fn generate_file(spec: &GenerateSpec, out: &Path, progress: impl FnMut(u32)) -> Result<Generated, GenerateError> {
    let io = |source| GenerateError::Io {
        path: out.display().to_string(),
        source,
    };
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = tempfile::Builder::new()
        .prefix(".warden-gen-")
        .suffix(".mcap")
        .tempfile_in(dir)
        .map_err(io)?;
    let file = tmp.as_file().try_clone().map_err(io)?;
    let (buf, generated) = generate_into(spec, BufWriter::new(file), progress)?;
    let file = buf.into_inner().map_err(|e| io(e.into_error()))?;
    file.sync_all().map_err(io)?;
    tmp.persist(out).map_err(|e| io(e.error))?;
    Ok(generated)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::decode;
    use std::io::Cursor;

    #[test]
    fn generated_files_pass_ingestion_and_round_trip() {
        for env in super::super::NAMES {
            let spec = GenerateSpec {
                env: env.to_string(),
                params: Params::default(),
                behavior: BehaviorSpec::Mixed,
                episodes: 4,
                seed: 5,
                layout: Layout::default(),
            };
            let (cur, g) = generate_into(&spec, Cursor::new(Vec::new()), |_| {}).unwrap();
            let bytes = cur.into_inner();
            let d = decode(&bytes[..], "/warden/transitions").unwrap_or_else(|e| panic!("{env}: {e}"));
            assert_eq!(d.dataset.len() as u64, g.transitions, "{env}");
            assert_eq!(d.dataset.episodes.len(), 4);
            assert_eq!(d.ignored_topics.get(EPISODES_TOPIC), Some(&4));
            let stats = d.dataset.stats();
            assert!(
                (stats.episode_return.mean - g.mean_return).abs() < 1e-3 * g.mean_return.abs().max(1.0),
                "{env}"
            );
            assert!(
                d.dataset.episodes.iter().all(|e| !e.terminated),
                "{env}: episodes end by timeout"
            );
            assert!(d.dataset.timeouts.iter().filter(|t| **t).count() == 4);
            assert!(!d.dataset.metadata.reward_range_derived);
            // Same spec, same bytes: generation is deterministic.
            let (again, _) = generate_into(&spec, Cursor::new(Vec::new()), |_| {}).unwrap();
            assert_eq!(again.into_inner(), bytes, "{env} not deterministic");
        }
    }
}
