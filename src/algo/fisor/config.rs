use crate::algo::nn::fasttrain::TrainEngine;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::algo::config::{Preset, check_range, resolve};
use crate::algo::iql::CostEnsemble;
use crate::algo::nn::diffusion::SamplerNoise;
use crate::algo::nn::mlp::Activation;
use crate::algo::nn::resnet::EpsNetShape;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FisorConfig {
    pub preset: Preset,
    /// Training iterations (each: `actor_updates` actor steps and one critic step).
    pub steps: u64,
    pub critic_hidden: usize,
    pub critic_layers: usize,
    pub critic_activation: Activation,
    pub critic_batch: usize,
    pub actor: EpsNetShape,
    pub actor_batch: usize,
    pub actor_updates: u32,
    pub lr: f64,
    /// Cosine decay horizon of the actor learning rate (in actor updates).
    pub actor_lr_decay_steps: u64,
    pub gamma: f64,
    /// Target-critic EMA rate.
    pub tau: f64,
    /// EMA rate of the sampling (target) actor.
    pub actor_tau: f64,
    pub expectile: f64,
    pub cost_expectile: f64,
    pub reward_temperature: f64,
    pub cost_temperature: f64,
    pub reward_weight_clip: f64,
    pub cost_weight_clip: f64,
    /// h = cost_scale for c > 0, −1 otherwise.
    pub cost_scale: f64,
    /// How the two Q_h heads combine into V_h's target: `mean` (default) or `max` (FISOR's code).
    pub cost_ensemble: CostEnsemble,
    pub diffusion_steps: usize,
    pub sampler_noise: SamplerNoise,
    /// Candidates sampled at deployment; the lowest Q_h wins.
    pub candidates: usize,
    /// Rescale rewards by max_steps / (R_max − R_min) as FISOR does.
    pub normalize_rewards: bool,
    /// Engine of the actor's training: `fast` (hand-written backward on GEMM) or `burn`
    /// (autodiff, the reference). The critics always train on burn.
    pub train_engine: TrainEngine,
    pub checkpoint_every: u64,
    pub report_every: u64,
    /// Testing aid: fail at this step on the first `fail_attempts` attempts.
    pub fail_at_step: Option<u64>,
    pub fail_attempts: u32,
}

fn defaults(p: Preset) -> Value {
    let (steps, ch, cl, cb, ab, au, actor, atau, every) = match p {
        Preset::Tiny => (
            300,
            32,
            2,
            64,
            64,
            1,
            json!({"hidden": 32, "blocks": 1, "time_dim": 16, "cond_dim": 32, "dropout": 0.1}),
            0.005,
            100,
        ),
        Preset::CpuSmall => (
            10_000,
            64,
            2,
            256,
            256,
            1,
            json!({"hidden": 64, "blocks": 2, "time_dim": 16, "cond_dim": 32, "dropout": 0.1}),
            0.005,
            1_000,
        ),
        Preset::Paper => (
            1_000_000,
            256,
            2,
            256,
            1024,
            2,
            json!({"hidden": 256, "blocks": 3, "time_dim": 64, "cond_dim": 128, "dropout": 0.1}),
            0.001,
            50_000,
        ),
    };
    json!({
        "steps": steps, "critic_hidden": ch, "critic_layers": cl, "critic_activation": "relu", "critic_batch": cb,
        "actor": actor, "actor_batch": ab, "actor_updates": au, "lr": 3e-4, "actor_lr_decay_steps": 3_000_000,
        "gamma": 0.99, "tau": 0.005, "actor_tau": atau, "expectile": 0.9, "cost_expectile": 0.9,
        "reward_temperature": 3.0, "cost_temperature": 5.0, "reward_weight_clip": 100.0, "cost_weight_clip": 150.0,
        "cost_scale": 25.0, "cost_ensemble": "mean", "diffusion_steps": 5, "sampler_noise": "beta", "candidates": 16, "normalize_rewards": true,
        "train_engine": "fast",
        "checkpoint_every": every, "report_every": 20.min(every), "fail_at_step": null, "fail_attempts": 1,
    })
}

impl FisorConfig {
    pub fn parse(v: &Value) -> Result<(Self, Value), crate::algo::config::ConfigError> {
        let (c, echo): (FisorConfig, Value) = resolve(v, defaults)?;
        check_range("steps", c.steps, 1, 100_000_000)?;
        check_range("critic_hidden", c.critic_hidden, 1, 8192)?;
        check_range("critic_layers", c.critic_layers, 1, 16)?;
        check_range("critic_batch", c.critic_batch, 1, 1 << 16)?;
        check_range("actor_batch", c.actor_batch, 1, 1 << 16)?;
        check_range("actor_updates", c.actor_updates, 1, 16)?;
        check_range("actor.hidden", c.actor.hidden, 1, 8192)?;
        check_range("actor.blocks", c.actor.blocks, 0, 32)?;
        check_range("actor.time_dim", c.actor.time_dim, 2, 4096)?;
        check_range("actor.cond_dim", c.actor.cond_dim, 1, 4096)?;
        check_range("diffusion_steps", c.diffusion_steps, 1, 1000)?;
        check_range("candidates", c.candidates, 1, 4096)?;
        check_range("checkpoint_every", c.checkpoint_every, 1, u64::MAX)?;
        check_range("report_every", c.report_every, 1, u64::MAX)?;
        if c.actor.time_dim % 2 != 0 {
            return Err(format!("`actor.time_dim`: {} must be even", c.actor.time_dim).into());
        }
        for (k, v, lo, hi) in [
            ("lr", c.lr, 0.0, 1.0),
            ("gamma", c.gamma, 0.0, 1.0),
            ("tau", c.tau, 0.0, 1.0),
            ("actor_tau", c.actor_tau, 0.0, 1.0),
            ("expectile", c.expectile, 0.5, 1.0),
            ("cost_expectile", c.cost_expectile, 0.5, 1.0),
            ("actor.dropout", c.actor.dropout, 0.0, 0.99),
        ] {
            if !((lo..hi).contains(&v) || (k == "actor.dropout" && v == 0.0)) {
                return Err(format!("`{k}`: {v} is outside [{lo}, {hi})").into());
            }
        }
        for (k, v) in [
            ("reward_temperature", c.reward_temperature),
            ("cost_temperature", c.cost_temperature),
            ("reward_weight_clip", c.reward_weight_clip),
            ("cost_weight_clip", c.cost_weight_clip),
            ("cost_scale", c.cost_scale),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`{k}`: {v} must be a positive number").into());
            }
        }
        Ok((c, echo))
    }
}
