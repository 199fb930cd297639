//! A training job's memory, estimated at submission from the dataset's shape and the validated
//! config, so that a job which cannot fit is refused before it is queued instead of taking the
//! worker down (`jobs.max_job_memory_bytes`). The estimate errs high: weights count with their
//! gradients and Adam moments, activations with what autodiff keeps, the dataset with the
//! trainer's own tensors of it. docs/jobs.md, "Memory", lists the terms.

use serde::Serialize;
use serde_json::Value;

use super::baselines::action_grid;
use super::baselines::bc::BcConfig;
use super::baselines::bplc::BplcConfig;
use super::copo::CopoConfig;
use super::fisor::FisorConfig;
use super::nn::resnet::EpsNetShape;
use super::sdqc::SdqcConfig;
use crate::dataset::Space;

/// What the estimate needs to know about a dataset (its stored record has all of it).
#[derive(Debug, Clone)]
pub struct Shape {
    pub transitions: u64,
    pub observation_space: Space,
    pub action_space: Space,
}

impl Shape {
    fn obs(&self) -> u64 {
        self.observation_space.dim() as u64
    }
    fn act(&self) -> u64 {
        self.action_space.dim() as u64
    }
    /// The decoded columns as a trainer holds them (what `datasets.max_decoded_bytes` counts).
    pub fn column_bytes(&self) -> u64 {
        let floats = 2 * self.obs() + self.act();
        self.transitions.saturating_mul(8 + 4 + 4 * floats + 4 + 4 + 1 + 1)
    }
    /// (states, actions) when both spaces are discrete: the tabular solvers' case.
    fn tabular(&self) -> Option<(u64, u64)> {
        match (&self.observation_space, &self.action_space) {
            (Space::Discrete { n: s }, Space::Discrete { n: a }) => Some((*s, *a)),
            _ => None,
        }
    }
}

/// An estimate as named parts (bytes), largest first in [`Estimate::describe`].
#[derive(Debug, Clone, Default, Serialize)]
pub struct Estimate {
    pub parts: Vec<(String, u64)>,
}

/// The process itself (binary, allocator, thread stacks, burn's kernels) before any job data.
const RUNTIME_BYTES: u64 = 96 << 20;

impl Estimate {
    pub fn total(&self) -> u64 {
        self.parts.iter().fold(0u64, |t, (_, b)| t.saturating_add(*b))
    }

    fn add(&mut self, name: impl Into<String>, bytes: u64) {
        self.parts.push((name.into(), bytes));
    }

    /// `copies` networks of the shape [`mlp_bytes`] takes.
    fn mlp(&mut self, name: &str, copies: u64, net: [u64; 5]) {
        self.add(name, mlp_bytes(net).saturating_mul(copies));
    }

    /// "1.2 GiB (dataset columns ×3 0.8 GiB, …)".
    pub fn describe(&self) -> String {
        let mut parts = self.parts.clone();
        parts.sort_by_key(|p| std::cmp::Reverse(p.1));
        let list: Vec<String> = parts.iter().map(|(n, b)| format!("{n} {}", human(*b))).collect();
        format!("{} ({})", human(self.total()), list.join(", "))
    }
}

/// [input, hidden, layers, output, batch] of a multi-layer perceptron: weights with gradients
/// and two Adam moments (4 copies), and per batch row the activations forward and backward
/// (6 floats per unit: pre-activation, output, what autodiff saves, and their gradients).
fn mlp_bytes([input, hidden, layers, output, batch]: [u64; 5]) -> u64 {
    let layers = layers.max(1);
    let params = input * hidden + (layers - 1) * hidden * hidden + hidden * output + layers * hidden + output;
    let activations = batch * (hidden * layers + input + output) * 6;
    (params * 4 + activations) * 4
}

/// A diffusion ε-network as an MLP (residual blocks of two layers, time and condition inputs).
fn eps_net(act: u64, cond: u64, shape: &EpsNetShape, batch: u64) -> [u64; 5] {
    let input = act + cond + shape.cond_dim as u64 + shape.time_dim as u64;
    [input, shape.hidden as u64, 2 * shape.blocks as u64 + 2, act, batch]
}

pub fn human(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

/// The estimate for a validated config of a dataset-training algorithm.
pub fn estimate(algorithm: &str, config: &Value, shape: &Shape) -> Result<Estimate, crate::algo::config::ConfigError> {
    let mut e = Estimate::default();
    e.add("runtime", RUNTIME_BYTES);
    // The dataset, and the trainer's copies of it (normalized observations and next
    // observations, tensors of them): a BC trainer on 600k transitions peaked at 2.4× the
    // columns (docs/experiments/2026-12-24-job-memory.md).
    e.add("dataset columns ×3", shape.column_bytes().saturating_mul(3));
    let (n, obs, act) = (shape.transitions, shape.obs(), shape.act());
    match algorithm {
        "bc-all" | "bc-safe" => {
            let (c, _) = BcConfig::parse(config)?;
            let out = discrete_n(&shape.action_space).unwrap_or(2 * act);
            e.mlp(
                "policy network",
                1,
                [obs, c.hidden as u64, c.layers as u64, out, c.batch_size as u64],
            );
        }
        "bplc" => {
            let (c, _) = BplcConfig::parse(config)?;
            if let Some((s, a)) = shape.tabular() {
                tabular_model(&mut e, s, a);
            } else {
                let f = &c.neural;
                let grid = grid_size(&shape.action_space, f.action_levels);
                // Reward and cost Q heads over the grid, and each state's values over the grid.
                let net = [obs, f.hidden as u64, f.layers as u64, grid, f.batch_size as u64];
                e.mlp("Q networks ×2", 2, net);
                e.add("per-state grid values", n.saturating_mul(grid) * 4 * 2);
            }
        }
        "copo" | "episode-bc" => {
            let (c, _) = if algorithm == "copo" {
                CopoConfig::parse(config)?
            } else {
                super::episode_bc::parse(config)?
            };
            if let Some((s, a)) = shape.tabular() {
                tabular_model(&mut e, s, a);
                // The ground metric between state-action pairs (Wasserstein terms), dense.
                e.add("state-action metric", (s * a).saturating_mul(s * a).saturating_mul(8));
            } else {
                let nc = &c.neural;
                let (h, l, b) = (nc.hidden as u64, nc.layers as u64, nc.batch_size as u64);
                let rp = &nc.reward_policy;
                e.mlp("critics ×3", 3, [obs + act, h, l, 1, b]);
                let heads = 2 * act * nc.actor_components.max(1) as u64;
                e.mlp("actor", 1, [obs, h, l, heads, b]);
                let algae = [
                    obs + act,
                    rp.hidden as u64,
                    rp.layers as u64,
                    2 * act,
                    rp.batch_size as u64,
                ];
                e.mlp("reward policy (AlgaeDICE)", 1, algae);
                let ratio = [obs + act, nc.ratio.hidden as u64, 2, 1, nc.ratio.batch_size as u64];
                e.mlp("ratio network", 1, ratio);
                // Per-transition ratios, values and weights kept over the whole dataset.
                e.add("per-transition values", n.saturating_mul(16 * 4));
            }
        }
        "fisor" => {
            let (c, _) = FisorConfig::parse(config)?;
            let (ch, cl, cb) = (c.critic_hidden as u64, c.critic_layers as u64, c.critic_batch as u64);
            // Reward and cost Q pairs, their targets, V_r and V_h.
            e.mlp("critics ×6", 6, [obs + act, ch, cl, 1, cb]);
            let actor = eps_net(act, obs, &c.actor, c.actor_batch as u64);
            e.mlp("diffusion actor ×2 (with EMA)", 2, actor);
            e.add("deployment candidates", (c.candidates as u64) * (obs + act) * 4 * 64);
        }
        "sdqc" => {
            let (c, _) = SdqcConfig::parse(config)?;
            let (p1, p2, p3) = (&c.phase1, &c.phase2, &c.phase3);
            let z = p2.encoder.shape(obs as usize).z_dim as u64;
            e.mlp("behaviour cloner", 1, eps_net(act, obs, &p1.net, p1.batch as u64));
            // Phase 1's K behaviour actions for every dataset state: live, and twice more while
            // a checkpoint holds them (its encoding, the frame to the worker).
            let k = p1.behaviour_actions as u64;
            e.add("behaviour action sets", n.saturating_mul(k).saturating_mul(act * 4 * 3));
            let eh = p2.encoder.hidden as u64;
            e.mlp("encoders ×2", 2, [obs, eh, 2, z, p2.batch as u64]);
            e.mlp(
                "critics ×8",
                8,
                [z + act, p2.critic_hidden as u64, 2, 1, p2.batch as u64],
            );
            // Per-state representations (z_r, z_h of states and next states) and the frozen
            // phase-2 values, weights and diagnostics of phase 3; sized on a measured run
            // (docs/experiments/2026-12-24-job-memory.md).
            let per_state = (4 * z + 48) * 4 * 2;
            e.add("per-state representations and values", n.saturating_mul(per_state));
            let cond: u64 = p3
                .condition
                .dims(obs as usize, z as usize)
                .iter()
                .map(|d| *d as u64)
                .sum();
            e.mlp(
                "three policies (with EMA)",
                6,
                eps_net(act, cond, &p3.net, p3.batch as u64),
            );
        }
        other => return Err(format!("no memory estimate for `{other}`").into()),
    }
    Ok(e)
}

fn discrete_n(space: &Space) -> Option<u64> {
    match space {
        Space::Discrete { n } => Some(*n),
        Space::Box { .. } => None,
    }
}

fn grid_size(space: &Space, levels: usize) -> u64 {
    match space {
        Space::Discrete { n } => *n,
        Space::Box { low, .. } => (levels as u64)
            .checked_pow(low.len() as u32)
            .unwrap_or(u64::MAX)
            .min(action_grid::MAX_ACTIONS as u64),
    }
}

/// The empirical model: next-state distributions |S|·|A|·|S| (f64), with the solver's working
/// copies of the same size (occupancies, the LP's rows).
fn tabular_model(e: &mut Estimate, states: u64, actions: u64) {
    let pairs = states.saturating_mul(actions);
    e.add(
        "tabular model |S|²·|A| ×3",
        pairs.saturating_mul(states).saturating_mul(8 * 3),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxed(d: usize) -> Space {
        Space::Box {
            low: vec![-1.0; d],
            high: vec![1.0; d],
        }
    }

    #[test]
    fn tabular_copo_grows_with_the_square_of_the_pairs() {
        let shape = |s| Shape {
            transitions: 1000,
            observation_space: Space::Discrete { n: s },
            action_space: Space::Discrete { n: 4 },
        };
        let cfg = serde_json::json!({});
        let small = estimate("copo", &cfg, &shape(25)).unwrap().total();
        let big = estimate("copo", &cfg, &shape(10_000)).unwrap().total();
        // (10,000·4)² · 8 bytes of metric alone is 12.8 GB.
        assert!(big > 12_800_000_000, "{big}");
        assert!(small < 200 << 20, "{small}");
    }

    #[test]
    fn every_algorithm_counts_its_models_beside_the_dataset() {
        let shape = Shape {
            transitions: 100_000,
            observation_space: boxed(10),
            action_space: boxed(2),
        };
        for a in super::super::registry::TRAINING {
            let e = estimate(a, &serde_json::json!({}), &shape).unwrap();
            let models: u64 = e
                .parts
                .iter()
                .filter(|(name, _)| name != "runtime" && !name.starts_with("dataset columns"))
                .map(|(_, b)| b)
                .sum();
            assert!(models > 0, "{a} counts no model: {}", e.describe());
        }
    }
}
