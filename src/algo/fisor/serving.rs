//! The `serving` block of a FISOR artifact, one type for the trainer that writes it and the
//! runtime that reads it.

use serde::{Deserialize, Serialize};

use crate::algo::nn::diffusion::SamplerNoise;
use crate::algo::nn::mlp::Activation;
use crate::algo::nn::resnet::EpsNetShape;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FisorServing {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub actor: EpsNetShape,
    pub critic_hidden: usize,
    pub critic_layers: usize,
    pub critic_activation: Activation,
    pub diffusion_steps: usize,
    pub sampler_noise: SamplerNoise,
    pub candidates: usize,
    pub action_mid: Vec<f32>,
    pub action_half: Vec<f32>,
    /// The reward normalization the critics were trained with (informational).
    #[serde(default = "crate::algo::artifact::unscaled")]
    pub reward_scale: f32,
}
