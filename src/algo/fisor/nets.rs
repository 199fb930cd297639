//! FISOR's networks and the prepared training data.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::algo::TrainError;
use crate::algo::iql::feasibility_signal;
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::dataset::{Dataset, Space};
use crate::rng::Rng;

/// Reward and safety critics: Q ensembles on [s, a], values on s.
#[derive(Module, Debug)]
pub struct Critics {
    pub q_r: Vec<Mlp>,
    pub v_r: Mlp,
    pub q_h: Vec<Mlp>,
    pub v_h: Mlp,
}

impl Critics {
    pub fn new(
        obs: usize,
        act: usize,
        hidden: usize,
        layers: usize,
        act_fn: Activation,
        rng: &mut Rng,
        device: &Device,
    ) -> Self {
        let q = |rng: &mut Rng| Mlp::new(obs + act, hidden, layers, 1, act_fn, rng, device);
        Self {
            q_r: vec![q(rng), q(rng)],
            v_r: Mlp::new(obs, hidden, layers, 1, act_fn, rng, device),
            q_h: vec![q(rng), q(rng)],
            v_h: Mlp::new(obs, hidden, layers, 1, act_fn, rng, device),
        }
    }

    /// min over the reward ensemble, [B, 1].
    pub fn q_r_min(&self, sa: Tensor<2>) -> Tensor<2> {
        self.q_r[0].forward(sa.clone()).min_pair(self.q_r[1].forward(sa))
    }

    /// max over the safety ensemble (pessimistic), [B, 1].
    pub fn q_h_max(&self, sa: Tensor<2>) -> Tensor<2> {
        self.q_h_target(sa, crate::algo::iql::CostEnsemble::Max)
    }

    /// The Q_h heads combined as V_h's training target.
    pub fn q_h_target(&self, sa: Tensor<2>, e: crate::algo::iql::CostEnsemble) -> Tensor<2> {
        e.combine_tensor(self.q_h[0].forward(sa.clone()), self.q_h[1].forward(sa))
    }
}

/// Training data in the form FISOR uses: actions scaled into [−1, 1], rewards rescaled,
/// h = ±feasibility signal, masks = 1 − (terminal ∨ timeout).
pub struct Prepared {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub observations: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub h: Vec<f32>,
    pub masks: Vec<f32>,
    /// Affine map of the action box: a = x·half + mid.
    pub action_mid: Vec<f32>,
    pub action_half: Vec<f32>,
    pub reward_scale: f32,
}

impl Prepared {
    /// `algorithm` names the trainer in the error a discrete action space gets.
    pub fn new(d: &Dataset, algorithm: &str, cost_scale: f32, normalize_rewards: bool) -> Result<Self, TrainError> {
        let (mid, half): (Vec<f32>, Vec<f32>) = match &d.action_space {
            Space::Box { low, high } => low
                .iter()
                .zip(high)
                .map(|(l, h)| {
                    if l.is_finite() && h.is_finite() && h > l {
                        (((l + h) / 2.0) as f32, ((h - l) / 2.0) as f32)
                    } else {
                        (0.0, 1.0)
                    }
                })
                .unzip(),
            Space::Discrete { n } => {
                return Err(TrainError::Config(format!(
                    "{algorithm} needs a box (continuous) action space; this dataset's is discrete (n = {n})"
                )));
            }
        };
        let lim = 1.0 - 1e-5;
        let ad = d.act_dim();
        let actions = d
            .actions
            .iter()
            .enumerate()
            .map(|(i, a)| ((a - mid[i % ad]) / half[i % ad]).clamp(-lim, lim))
            .collect();
        let span = d.metadata.reward_max - d.metadata.reward_min;
        let max_steps = d.episodes.iter().map(|e| e.len).max().unwrap_or(1) as f64;
        let reward_scale = if normalize_rewards && span > 1e-9 {
            (max_steps / span) as f32
        } else {
            1.0
        };
        Ok(Self {
            obs_dim: d.obs_dim(),
            act_dim: ad,
            observations: d.observations.clone(),
            next_observations: d.next_observations.clone(),
            actions,
            rewards: d.rewards.iter().map(|r| r * reward_scale).collect(),
            h: d.costs.iter().map(|c| feasibility_signal(*c, cost_scale)).collect(),
            masks: d
                .terminals
                .iter()
                .zip(&d.timeouts)
                .map(|(t, o)| if *t || *o { 0.0 } else { 1.0 })
                .collect(),
            action_mid: mid,
            action_half: half,
            reward_scale,
        })
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Gathers rows `idx` of a row-major column of width `w`.
    pub fn gather(col: &[f32], w: usize, idx: &[usize], out: &mut Vec<f32>) {
        out.clear();
        for &i in idx {
            out.extend_from_slice(&col[i * w..(i + 1) * w]);
        }
    }
}
