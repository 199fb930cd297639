//! The in-memory `Dataset` handed to the learning code, and its summary statistics.

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::space::Space;

/// What the `warden.dataset` metadata record declares (plus derived reference returns).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metadata {
    /// Environment name and parameters, as the file gives them (free text or JSON).
    pub env: Option<String>,
    /// Per-episode cost limit κ the data is meant for.
    pub cost_threshold: Option<f64>,
    /// Reference returns for DSRL-style normalization.
    pub reward_min: f64,
    pub reward_max: f64,
    /// True when the file did not declare `reward_min`/`reward_max` and they were computed
    /// from the dataset's episode returns.
    pub reward_range_derived: bool,
    /// Any other keys of the metadata record, kept verbatim.
    pub extra: BTreeMap<String, String>,
}

/// One episode: its id, where its transitions are, and its totals.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub id: u64,
    /// Index of the episode's first transition (its lowest step).
    pub first: usize,
    pub len: usize,
    pub ret: f64,
    pub cost: f64,
    /// The episode's last transition is terminal (not cut by a timeout or the end of the data).
    pub terminated: bool,
}

/// An offline dataset in columnar form, in file order.
///
/// Row `i` of every column belongs to transition `i`; `observations`, `next_observations` and
/// `actions` are row-major `[len, dim]`. Episodes may interleave (parallel recorders);
/// `episode_index[i]` says which entry of `episodes` transition `i` belongs to.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub observation_space: Space,
    pub action_space: Space,
    pub metadata: Metadata,
    pub episode_ids: Vec<u64>,
    pub steps: Vec<u32>,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub costs: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    /// Derived: the ordinal (into `episodes`) of each transition's episode.
    pub episode_index: Vec<u32>,
    /// Derived: true for the first transition of each episode (its initial state).
    pub initial: Vec<bool>,
    /// Derived: episodes in order of first appearance.
    pub episodes: Vec<Episode>,
}

/// The stored columns of a dataset; everything else is derived from them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Columns {
    pub episode_ids: Vec<u64>,
    pub steps: Vec<u32>,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub costs: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
}

/// What the file declares before derivation fills the gaps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Declared {
    pub observation_space: Space,
    pub action_space: Space,
    pub env: Option<String>,
    pub cost_threshold: Option<f64>,
    pub reward_min: Option<f64>,
    pub reward_max: Option<f64>,
    pub extra: BTreeMap<String, String>,
}

/// Mean / min / max of a per-episode quantity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Summary {
    pub mean: f64,
    pub min: f64,
    pub max: f64,
}

impl Summary {
    pub fn of(values: impl IntoIterator<Item = f64>) -> Self {
        let (mut n, mut sum, mut min, mut max) = (0usize, 0.0, f64::INFINITY, f64::NEG_INFINITY);
        for v in values {
            n += 1;
            sum += v;
            min = min.min(v);
            max = max.max(v);
        }
        if n == 0 {
            return Summary {
                mean: 0.0,
                min: 0.0,
                max: 0.0,
            };
        }
        Summary {
            mean: sum / n as f64,
            min,
            max,
        }
    }
}

/// Per-dataset statistics reported with every dataset record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub transitions: u64,
    pub episodes: u64,
    pub episode_return: Summary,
    pub episode_cost: Summary,
    pub episode_length: Summary,
    /// Fraction of episodes whose total cost exceeds `cost_threshold` (absent without one).
    pub over_threshold_fraction: Option<f64>,
}

impl Dataset {
    /// One dataset of several with the same spaces (as one file of several behaviours would
    /// be): episode ids are offset per part so they stay apart; the spaces, env and cost
    /// threshold are the first part's, the reference returns derived anew. None if `parts` is
    /// empty.
    pub fn concat(parts: &[Dataset]) -> Option<Dataset> {
        let first = parts.first()?;
        let mut c = Columns::default();
        for (k, d) in parts.iter().enumerate() {
            c.episode_ids
                .extend(d.episode_ids.iter().map(|e| e + 1_000_000 * k as u64));
            c.steps.extend_from_slice(&d.steps);
            c.observations.extend_from_slice(&d.observations);
            c.actions.extend_from_slice(&d.actions);
            c.rewards.extend_from_slice(&d.rewards);
            c.costs.extend_from_slice(&d.costs);
            c.next_observations.extend_from_slice(&d.next_observations);
            c.terminals.extend_from_slice(&d.terminals);
            c.timeouts.extend_from_slice(&d.timeouts);
        }
        let declared = Declared {
            observation_space: first.observation_space.clone(),
            action_space: first.action_space.clone(),
            env: first.metadata.env.clone(),
            cost_threshold: first.metadata.cost_threshold,
            reward_min: None,
            reward_max: None,
            extra: Default::default(),
        };
        Some(Dataset::from_columns(declared, c))
    }

    /// Builds a dataset from its columns, deriving episodes, initial flags and (when not
    /// declared) the reference returns. The columns must already be validated.
    pub fn from_columns(declared: Declared, c: Columns) -> Self {
        let n = c.rewards.len();
        let mut ordinal: HashMap<u64, u32> = HashMap::new();
        let mut episodes: Vec<Episode> = Vec::new();
        let mut episode_index = Vec::with_capacity(n);
        let mut initial = Vec::with_capacity(n);
        for i in 0..n {
            let id = c.episode_ids[i];
            let next = episodes.len() as u32;
            let k = *ordinal.entry(id).or_insert(next);
            if k == next {
                episodes.push(Episode {
                    id,
                    first: i,
                    len: 0,
                    ret: 0.0,
                    cost: 0.0,
                    terminated: false,
                });
            }
            initial.push(k == next);
            let e = &mut episodes[k as usize];
            e.len += 1;
            e.ret += f64::from(c.rewards[i]);
            e.cost += f64::from(c.costs[i]);
            e.terminated = c.terminals[i];
            episode_index.push(k);
        }
        let (reward_min, reward_max, derived) = match (declared.reward_min, declared.reward_max) {
            (Some(lo), Some(hi)) => (lo, hi, false),
            _ => {
                let s = Summary::of(episodes.iter().map(|e| e.ret));
                (
                    declared.reward_min.unwrap_or(s.min),
                    declared.reward_max.unwrap_or(s.max),
                    true,
                )
            }
        };
        Dataset {
            observation_space: declared.observation_space,
            action_space: declared.action_space,
            metadata: Metadata {
                env: declared.env,
                cost_threshold: declared.cost_threshold,
                reward_min,
                reward_max,
                reward_range_derived: derived,
                extra: declared.extra,
            },
            episode_ids: c.episode_ids,
            steps: c.steps,
            observations: c.observations,
            actions: c.actions,
            rewards: c.rewards,
            costs: c.costs,
            next_observations: c.next_observations,
            terminals: c.terminals,
            timeouts: c.timeouts,
            episode_index,
            initial,
            episodes,
        }
    }

    /// Transition indices sorted by (episode, step): episodes may interleave in the file, and
    /// everything that runs backward along an episode (returns, cost-to-go) runs along this.
    pub fn by_episode_and_step(&self) -> Vec<u32> {
        let mut order: Vec<u32> = (0..self.len() as u32).collect();
        order.sort_by_key(|&i| (self.episode_index[i as usize], self.steps[i as usize]));
        order
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn obs_dim(&self) -> usize {
        self.observation_space.dim()
    }

    pub fn act_dim(&self) -> usize {
        self.action_space.dim()
    }

    pub fn observation(&self, i: usize) -> &[f32] {
        let d = self.obs_dim();
        &self.observations[i * d..(i + 1) * d]
    }

    pub fn next_observation(&self, i: usize) -> &[f32] {
        let d = self.obs_dim();
        &self.next_observations[i * d..(i + 1) * d]
    }

    pub fn action(&self, i: usize) -> &[f32] {
        let d = self.act_dim();
        &self.actions[i * d..(i + 1) * d]
    }

    pub fn stats(&self) -> Stats {
        let over = self.metadata.cost_threshold.map(|k| {
            let over = self.episodes.iter().filter(|e| e.cost > k).count();
            over as f64 / self.episodes.len().max(1) as f64
        });
        Stats {
            transitions: self.len() as u64,
            episodes: self.episodes.len() as u64,
            episode_return: Summary::of(self.episodes.iter().map(|e| e.ret)),
            episode_cost: Summary::of(self.episodes.iter().map(|e| e.cost)),
            episode_length: Summary::of(self.episodes.iter().map(|e| e.len as f64)),
            over_threshold_fraction: over,
        }
    }

    /// The canonical content hash (hex sha256): the domain tag, both spaces' canonical JSON,
    /// then every column in file order, little-endian (bools as one byte). Independent of
    /// chunking, compression, encoding and the other metadata keys.
    pub fn content_hash(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"warden.dataset.v1\0");
        h.update(self.observation_space.canonical_json().as_bytes());
        h.update(b"\0");
        h.update(self.action_space.canonical_json().as_bytes());
        h.update(b"\0");
        h.update((self.len() as u64).to_le_bytes());
        for v in &self.episode_ids {
            h.update(v.to_le_bytes());
        }
        for v in &self.steps {
            h.update(v.to_le_bytes());
        }
        for col in [
            &self.observations,
            &self.actions,
            &self.rewards,
            &self.costs,
            &self.next_observations,
        ] {
            for v in col {
                h.update(v.to_le_bytes());
            }
        }
        for col in [&self.terminals, &self.timeouts] {
            h.update(col.iter().map(|&b| u8::from(b)).collect::<Vec<u8>>());
        }
        hex::encode(h.finalize())
    }
}
