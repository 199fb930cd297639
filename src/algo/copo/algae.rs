//! Algorithm 1 stage A on continuous data: the reward-optimal policy π_R by AlgaeDICE (Nachum
//! et al. 2019; google-research `algae_dice/algae.py`), offline: every batch, and
//! the initial states, come from the dataset.
//!
//!   Q̄_k(s', a') = 0.05·Q_k(s', a') + 0.95·min(Q̄1, Q̄2)(s', a')          (critic mix, a' ∼ π)
//!   y_k = r + γ·mask·(Q̄_k(s', a') − τ·log π(a'|s'))
//!   critic, γ < 1: Σ_k mean(f(y_k − Q_k(s, a)) + (1−γ)·α·Q_k(s0, π))
//!   critic, γ = 1: Σ_k mean(f(λ + α + y_k − Q_k) − α·λ)                   (λ: learned offset)
//!   actor,  γ < 1: −½ Σ_k mean(sg(f'(y_k − Q_k))·(y_k − Q_k) + (1−γ)·α·Q_k(s0, π))
//!   actor,  γ = 1: −½ Σ_k mean(sg(f'(λ + α + y_k − Q_k))·(y_k − Q_k))
//!
//! plus orthogonal regularization of the actor's hidden layers; the temperature τ moves toward
//! the target entropy −dim(A); f(x) = |x|^p/p, f'(x) = clip(x, 0, 1e6)^(p−1).
//!
//! Rewards are divided by max |r| first (the returned policy does not depend on the scale
//! except through the temperature, which then means the same on every dataset).

use std::collections::BTreeMap;

use burn::module::{Module, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::prepared::{Batch, Prepared, cadence, draw};
use crate::algo::config::{Preset, check_range};
use crate::algo::nn::ema;
use crate::algo::nn::fasttrain::learner::load_burn_optimizer;
use crate::algo::nn::gaussian_actor::sample;
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::{Stop, TrainContext, TrainError, checkpoint};
use crate::rng::{Rng, rng};

/// `config.neural.reward_policy`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AlgaeConfig {
    pub steps: u64,
    pub hidden: usize,
    pub layers: usize,
    pub batch_size: usize,
    /// Discount of AlgaeDICE's objective (1 = its average-reward form).
    pub gamma: f64,
    pub lr_actor: f64,
    pub lr_critic: f64,
    pub lr_temperature: f64,
    /// AlgaeDICE's regularization weight (`algae_alpha`).
    pub algae_alpha: f64,
    /// p of f(x) = |x|^p/p (> 1).
    pub f_exponent: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    /// Critic steps per actor step (the target critics move with the actor).
    pub actor_every: u64,
    pub temperature_init: f64,
    pub learn_temperature: bool,
    /// Weight of the orthogonal regularizer on the actor's hidden layers.
    pub orthogonal_reg: f64,
}

pub fn defaults(p: Preset) -> Value {
    // AlgaeDICE's temperature starts at 1 and its log moves ~lr per actor step; with rewards
    // scaled to |r| ≤ 1 that much entropy swamps the reward for thousands of steps, so the
    // short tiny runs start it at 0.05.
    let (hidden, batch, steps, temperature) = match p {
        Preset::Tiny => (32, 128, 8_000, 0.05),
        Preset::CpuSmall => (64, 256, 20_000, 1.0),
        Preset::Paper => (256, 256, 200_000, 1.0),
    };
    json!({
        "steps": steps, "hidden": hidden, "layers": 2, "batch_size": batch, "gamma": 0.99,
        "lr_actor": 1e-3, "lr_critic": 1e-3, "lr_temperature": 1e-3, "algae_alpha": 0.01,
        "f_exponent": 1.5, "tau": 0.005, "actor_every": 2, "temperature_init": temperature,
        "learn_temperature": true, "orthogonal_reg": 1e-4,
    })
}

impl AlgaeConfig {
    pub fn check(&self) -> Result<(), crate::algo::config::ConfigError> {
        check_range("neural.reward_policy.steps", self.steps, 1, 100_000_000)?;
        check_range("neural.reward_policy.hidden", self.hidden, 1, 8192)?;
        check_range("neural.reward_policy.layers", self.layers, 1, 16)?;
        check_range("neural.reward_policy.batch_size", self.batch_size, 1, 1 << 16)?;
        check_range("neural.reward_policy.actor_every", self.actor_every, 1, 1_000)?;
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(format!("`neural.reward_policy.gamma`: {} is outside (0, 1]", self.gamma).into());
        }
        if !(self.f_exponent > 1.0 && self.f_exponent.is_finite()) {
            return Err(format!(
                "`neural.reward_policy.f_exponent`: {} must be > 1 (f(x) = |x|^p/p)",
                self.f_exponent
            )
            .into());
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return Err(format!("`neural.reward_policy.tau`: {} is outside (0, 1]", self.tau).into());
        }
        for (k, v) in [
            ("lr_actor", self.lr_actor),
            ("lr_critic", self.lr_critic),
            ("lr_temperature", self.lr_temperature),
            ("algae_alpha", self.algae_alpha),
            ("temperature_init", self.temperature_init),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`neural.reward_policy.{k}`: {v} must be > 0").into());
            }
        }
        if !(self.orthogonal_reg >= 0.0 && self.orthogonal_reg.is_finite()) {
            return Err(format!(
                "`neural.reward_policy.orthogonal_reg`: {} must be >= 0",
                self.orthogonal_reg
            )
            .into());
        }
        Ok(())
    }
}

/// Two Q networks on [s, a] and the average-reward offset λ (trained with them).
#[derive(Module, Debug)]
struct DoubleQ {
    q1: Mlp,
    q2: Mlp,
    offset: Param<Tensor<1>>,
}

impl DoubleQ {
    fn forward(&self, s: Tensor<2>, a: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let x = Tensor::cat(vec![s, a], 1);
        (self.q1.forward(x.clone()), self.q2.forward(x))
    }
}

#[derive(Module, Debug)]
struct Temperature {
    log: Param<Tensor<1>>,
}

fn scalar(v: f32, g: &mut Rng, dev: &Device) -> Param<Tensor<1>> {
    Param::initialized(
        ParamId::from(g.random::<u64>()),
        Tensor::from_data(TensorData::new(vec![v], [1]), dev),
    )
    .set_require_grad(true)
}

struct Nets {
    actor: Mlp,
    critic: DoubleQ,
    target: DoubleQ,
    temperature: Temperature,
    actor_optim: ModuleOptimizer,
    critic_optim: ModuleOptimizer,
    temperature_optim: ModuleOptimizer,
}

#[derive(Serialize, Deserialize)]
struct State {
    step: u64,
    rng: Rng,
    scalars: BTreeMap<String, f64>,
}

fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

impl Nets {
    fn encode(&self, st: &State) -> Result<Vec<u8>, TrainError> {
        let m = [
            checkpoint::module_bytes(&self.actor)?,
            checkpoint::module_bytes(&self.critic)?,
            checkpoint::module_bytes(&self.target)?,
            checkpoint::module_bytes(&self.temperature)?,
            self.actor_optim.into_bytes().map_err(compute)?.to_vec(),
            self.critic_optim.into_bytes().map_err(compute)?.to_vec(),
            self.temperature_optim.into_bytes().map_err(compute)?.to_vec(),
        ];
        let names = [
            "actor",
            "critic",
            "target",
            "temperature",
            "actor_optim",
            "critic_optim",
            "temperature_optim",
        ];
        let blobs: Vec<(&str, &[u8])> = names.iter().zip(&m).map(|(n, b)| (*n, &b[..])).collect();
        checkpoint::encode(st, &blobs)
    }

    fn decode(self, bytes: &[u8]) -> Result<(Self, State), TrainError> {
        let (st, blobs): (State, _) = checkpoint::decode(bytes)?;
        let b = |name| checkpoint::blob(&blobs, name);
        let opt = |o, name| load_burn_optimizer(o, b(name)?, name);
        Ok((
            Self {
                actor: checkpoint::load_module(self.actor, b("actor")?)?,
                critic: checkpoint::load_module(self.critic, b("critic")?)?,
                target: checkpoint::load_module(self.target, b("target")?)?,
                temperature: checkpoint::load_module(self.temperature, b("temperature")?)?,
                actor_optim: opt(self.actor_optim, "actor_optim")?,
                critic_optim: opt(self.critic_optim, "critic_optim")?,
                temperature_optim: opt(self.temperature_optim, "temperature_optim")?,
            },
            st,
        ))
    }
}

fn f(x: Tensor<2>, p: f64) -> Tensor<2> {
    x.abs().powf_scalar(p) / p
}

fn f_grad(x: Tensor<2>, p: f64) -> Tensor<2> {
    x.clamp(0.0, 1e6).powf_scalar(p - 1.0)
}

/// y_k for both critics (gradients reach the online critic through its 0.05 share, as in the
/// reference, and the actor through a' and log π).
fn targets(
    n: &Nets,
    b: &Batch,
    a2: Tensor<2>,
    logp2: Tensor<2>,
    temperature: f64,
    gamma: f64,
) -> (Tensor<2>, Tensor<2>) {
    let (t1, t2) = n.target.forward(b.s2.clone(), a2.clone());
    let tmin = t1.detach().min_pair(t2.detach()) * 0.95;
    let (o1, o2) = n.critic.forward(b.s2.clone(), a2);
    let soft = logp2 * temperature;
    let y = |o: Tensor<2>| b.r.clone() + b.mask.clone() * (o * 0.05 + tmin.clone() - soft.clone()) * gamma;
    (y(o1), y(o2))
}

/// Σ over hidden layers of ‖WᵀW ⊙ (1 − I)‖² (keras_utils.orthogonal_regularization).
fn orthogonal_penalty(actor: &Mlp, dev: &Device) -> Option<Tensor<1>> {
    actor
        .trunk_weights()
        .into_iter()
        .map(|w| {
            let [_, out] = w.dims();
            let off: Vec<f32> = (0..out * out)
                .map(|k| if k / out == k % out { 0.0 } else { 1.0 })
                .collect();
            let prod = w.clone().transpose().matmul(w);
            (prod * Tensor::from_data(TensorData::new(off, [out, out]), dev))
                .powi_scalar(2)
                .sum()
        })
        .reduce(|a, b| a + b)
}

/// The trained π_R (inference device) and a summary for the job's result.
pub(super) struct RewardPolicy {
    pub actor: Mlp,
    pub summary: Value,
}

pub(super) fn train(
    c: &AlgaeConfig,
    seed: u64,
    p: &Prepared,
    ctx: &mut dyn TrainContext,
) -> Result<RewardPolicy, TrainError> {
    let (od, ad, h) = (p.od, p.ad, c.hidden);
    let dev: Device = ctx.device().autodiff();
    let mut g = rng(seed);
    let relu = Activation::Relu;
    let double = |g: &mut Rng| DoubleQ {
        q1: Mlp::new(od + ad, h, c.layers, 1, relu, g, &dev),
        q2: Mlp::new(od + ad, h, c.layers, 1, relu, g, &dev),
        offset: scalar(0.0, g, &dev),
    };
    let critic = double(&mut g);
    let target = ema::update(double(&mut g), &critic, 1.0);
    let mut nets = Nets {
        actor: Mlp::new(od, h, c.layers, 2 * ad, relu, &mut g, &dev),
        critic,
        target,
        temperature: Temperature {
            log: scalar(c.temperature_init.ln() as f32, &mut g, &dev),
        },
        actor_optim: AdamConfig::new().init(),
        critic_optim: AdamConfig::new().init(),
        temperature_optim: AdamConfig::new().init(),
    };
    let mut st = State {
        step: 0,
        rng: g,
        scalars: BTreeMap::new(),
    };
    if let Some(bytes) = ctx.load_checkpoint()? {
        (nets, st) = nets.decode(&bytes)?;
    }
    let (gamma, alpha, pe) = (c.gamma, c.algae_alpha, c.f_exponent);
    let target_entropy = -(ad as f64);
    while st.step < c.steps {
        if let Some(stop) = ctx.stop_requested() {
            if stop == Stop::Shutdown {
                ctx.save_checkpoint("reward-policy", st.step, nets.encode(&st)?, false)?;
            }
            return Err(TrainError::Stopped(stop));
        }
        let b = draw(p, c.batch_size, &mut st.rng, &dev);
        let temperature = f64::from(nets.temperature.log.val().detach().exp().into_scalar::<f32>());
        let n = c.batch_size;
        let offset = |q: &DoubleQ| q.offset.val().reshape([1, 1]).expand([n, 1]);

        // Critic step: the actor's samples as constants.
        let (a2, logp2) = sample(&nets.actor, b.s2.clone(), b.eps2.clone(), ad);
        let (a0, _) = sample(&nets.actor, b.s0.clone(), b.eps0.clone(), ad);
        let (y1, y2) = targets(&nets, &b, a2.detach(), logp2.detach(), temperature, gamma);
        let (q1, q2) = nets.critic.forward(b.s.clone(), b.a.clone());
        let (i1, i2) = nets.critic.forward(b.s0.clone(), a0.detach());
        let critic_loss = if gamma < 1.0 {
            let part = |y: Tensor<2>, q: Tensor<2>, i: Tensor<2>| (f(y - q, pe) + i * ((1.0 - gamma) * alpha)).mean();
            part(y1, q1, i1) + part(y2, q2, i2)
        } else {
            let (lam, off) = (nets.critic.offset.val(), offset(&nets.critic));
            let part = |y: Tensor<2>, q: Tensor<2>| f(off.clone() + alpha + y - q, pe).mean() - lam.clone() * alpha;
            part(y1, q1) + part(y2, q2)
        };
        let critic_value = f64::from(critic_loss.clone().into_scalar::<f32>());
        if !critic_value.is_finite() {
            return Err(TrainError::Compute(format!(
                "AlgaeDICE's critic diverged at step {} (loss {critic_value}); lower `neural.reward_policy.lr_critic`",
                st.step
            )));
        }
        let gc = GradientsParams::from_grads(critic_loss.backward(), &nets.critic);
        nets.critic = nets.critic_optim.step(c.lr_critic, nets.critic, gc);

        let mut actor_value = f64::NAN;
        if st.step.is_multiple_of(c.actor_every) {
            let (a2, logp2) = sample(&nets.actor, b.s2.clone(), b.eps2.clone(), ad);
            let (a0, _) = sample(&nets.actor, b.s0.clone(), b.eps0.clone(), ad);
            let (y1, y2) = targets(&nets, &b, a2, logp2.clone(), temperature, gamma);
            let (q1, q2) = nets.critic.forward(b.s.clone(), b.a.clone());
            let (i1, i2) = nets.critic.forward(b.s0.clone(), a0);
            let loss = if gamma < 1.0 {
                let part = |y: Tensor<2>, q: Tensor<2>, i: Tensor<2>| {
                    let res = y - q.detach();
                    (f_grad(res.clone().detach(), pe) * res + i * ((1.0 - gamma) * alpha))
                        .mean()
                        .neg()
                };
                (part(y1, q1, i1) + part(y2, q2, i2)) * 0.5
            } else {
                let off = nets.critic.offset.val().detach().reshape([1, 1]).expand([n, 1]);
                let part = |y: Tensor<2>, q: Tensor<2>| {
                    let res = y - q.detach();
                    let w = f_grad((off.clone() + alpha + res.clone()).detach(), pe);
                    (w * res).mean().neg()
                };
                (part(y1, q1) + part(y2, q2)) * 0.5
            };
            let loss = match orthogonal_penalty(&nets.actor, &dev) {
                Some(pen) if c.orthogonal_reg > 0.0 => loss + pen * c.orthogonal_reg,
                _ => loss,
            };
            actor_value = f64::from(loss.clone().into_scalar::<f32>());
            let ga = GradientsParams::from_grads(loss.backward(), &nets.actor);
            nets.actor = nets.actor_optim.step(c.lr_actor, nets.actor, ga);
            if c.learn_temperature {
                let t = nets.temperature.log.val().exp().reshape([1, 1]).expand([n, 1]);
                let tl = (t * (logp2.detach().neg() - target_entropy)).mean();
                let gt = GradientsParams::from_grads(tl.backward(), &nets.temperature);
                nets.temperature = nets.temperature_optim.step(c.lr_temperature, nets.temperature, gt);
            }
            nets.target = ema::update(nets.target, &nets.critic, c.tau);
        }
        st.step += 1;
        st.scalars.insert("critic_loss".into(), critic_value);
        st.scalars.insert("temperature".into(), temperature);
        if actor_value.is_finite() {
            st.scalars.insert("actor_loss".into(), actor_value);
        }
        cadence(ctx, "reward-policy", st.step, c.steps, &st.scalars, || nets.encode(&st))?;
    }
    ctx.save_checkpoint("reward-policy", st.step, nets.encode(&st)?, true)?;
    Ok(RewardPolicy {
        actor: nets.actor.valid(),
        summary: json!({
            "algorithm": "algaedice",
            "steps": st.step,
            "gamma": gamma,
            "critic_loss": st.scalars.get("critic_loss"),
            "actor_loss": st.scalars.get("actor_loss"),
            "temperature": st.scalars.get("temperature"),
        }),
    })
}
