//! SDQC's two decoupled stacks: each has its own encoder, Q ensemble and value heads.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::algo::iql::CostEnsemble;
use crate::algo::nn::encoder::{Encoder, EncoderShape};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::rng::Rng;

/// Reward stack: z_r, Q_r ensemble (min), V_r (upper expectile).
#[derive(Module, Debug)]
pub struct RewardStack {
    pub enc: Encoder,
    pub q: Vec<Mlp>,
    pub v: Mlp,
}

/// Cost stack: z_h, Q_h ensemble (max), V_h^low (reverse expectile), V_h^up (expectile).
#[derive(Module, Debug)]
pub struct CostStack {
    pub enc: Encoder,
    pub q: Vec<Mlp>,
    pub v_low: Mlp,
    pub v_up: Mlp,
}

fn q_ens(z: usize, a: usize, h: usize, rng: &mut Rng, dev: &Device) -> Vec<Mlp> {
    (0..2)
        .map(|_| Mlp::new(z + a, h, 2, 1, Activation::Mish, rng, dev))
        .collect()
}

impl RewardStack {
    pub fn new(obs: usize, act: usize, enc: &EncoderShape, hidden: usize, rng: &mut Rng, dev: &Device) -> Self {
        Self {
            enc: Encoder::new(obs, enc, rng, dev),
            q: q_ens(enc.z_dim, act, hidden, rng, dev),
            v: Mlp::new(enc.z_dim, hidden, 2, 1, Activation::Mish, rng, dev),
        }
    }

    /// min_k Q_k([z, a]).
    pub fn q_agg(&self, za: Tensor<2>) -> Tensor<2> {
        self.q[0].forward(za.clone()).min_pair(self.q[1].forward(za))
    }
}

impl CostStack {
    pub fn new(obs: usize, act: usize, enc: &EncoderShape, hidden: usize, rng: &mut Rng, dev: &Device) -> Self {
        Self {
            enc: Encoder::new(obs, enc, rng, dev),
            q: q_ens(enc.z_dim, act, hidden, rng, dev),
            v_low: Mlp::new(enc.z_dim, hidden, 2, 1, Activation::Mish, rng, dev),
            v_up: Mlp::new(enc.z_dim, hidden, 2, 1, Activation::Mish, rng, dev),
        }
    }

    /// max_k Q_k([z, a]) (pessimistic for cost).
    pub fn q_agg(&self, za: Tensor<2>) -> Tensor<2> {
        self.q_target(za, CostEnsemble::Max)
    }

    /// The Q heads combined as the V heads' training target.
    pub fn q_target(&self, za: Tensor<2>, e: CostEnsemble) -> Tensor<2> {
        e.combine_tensor(self.q[0].forward(za.clone()), self.q[1].forward(za))
    }
}
