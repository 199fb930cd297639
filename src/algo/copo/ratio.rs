//! Algorithm 1 stage B on continuous data: w_R = d^{π_R}/d^D at every dataset pair, by a neural
//! DICE estimator (`dualdice::neural`): DualDICE for γ < 1 (the paper's choice), normalized
//! DICE at γ = 1 (GradientDICE, or normalized DICE at γ < 1, by choice). The expectation over a' ∼ π_R(s') uses `samples` actions per next
//! and initial state, drawn once from a fixed stream; terminal transitions have no successor.

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::dualdice::neural::{Estimator, Learner, Settings, Transition};
use super::prepared::{Prepared, cadence};
use crate::algo::config::{ConfigError, Preset, check_range};
use crate::algo::nn::gaussian_actor::sample;
use crate::algo::nn::mlp::Mlp;
use crate::algo::nn::{host, normal, tensor2};
use crate::algo::{Stop, TrainContext, TrainError};
use crate::rng::{derive, rng};

/// `config.neural.ratio`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RatioConfig {
    /// null: DualDICE when γ < 1, normalized DICE at γ = 1.
    pub estimator: Option<Estimator>,
    pub steps: u64,
    pub hidden: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Actions drawn from π_R per next / initial state.
    pub samples: usize,
    /// λ_n of GradientDICE's / normalized DICE's normalization.
    pub norm_weight: f64,
    /// Ratios are clipped to [0, max_ratio] before use (0 = no upper clip).
    pub max_ratio: f64,
    /// ζ's learning rate as a fraction of `lr` (ν's). null: 0.1 for GradientDICE (two-timescale,
    /// which keeps it stable), 1 for the others.
    pub zeta_lr_scale: Option<f64>,
}

pub fn defaults(p: Preset) -> Value {
    let (hidden, batch, steps, lr) = match p {
        Preset::Tiny => (32, 256, 2_000, 1e-3),
        Preset::CpuSmall => (64, 512, 10_000, 3e-4),
        Preset::Paper => (64, 2048, 100_000, 1e-4),
    };
    json!({
        "estimator": null, "steps": steps, "hidden": hidden, "batch_size": batch, "lr": lr,
        "samples": 4, "norm_weight": 1.0, "max_ratio": 0.0, "zeta_lr_scale": null,
    })
}

impl RatioConfig {
    pub fn check(&self) -> Result<(), crate::algo::config::ConfigError> {
        check_range("neural.ratio.steps", self.steps, 1, 100_000_000)?;
        check_range("neural.ratio.hidden", self.hidden, 1, 8192)?;
        check_range("neural.ratio.batch_size", self.batch_size, 1, 1 << 16)?;
        check_range("neural.ratio.samples", self.samples, 1, 64)?;
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("`neural.ratio.lr`: {} must be > 0", self.lr).into());
        }
        if !(self.norm_weight > 0.0 && self.norm_weight.is_finite()) {
            return Err(format!("`neural.ratio.norm_weight`: {} must be > 0", self.norm_weight).into());
        }
        if let Some(z) = self.zeta_lr_scale
            && !(z > 0.0 && z.is_finite())
        {
            return Err(format!("`neural.ratio.zeta_lr_scale`: {z} must be > 0 (or null)").into());
        }
        if !(self.max_ratio >= 0.0 && self.max_ratio.is_finite()) {
            return Err(format!(
                "`neural.ratio.max_ratio`: {} must be >= 0 (0 = no clip)",
                self.max_ratio
            )
            .into());
        }
        Ok(())
    }

    /// The estimator for discount `gamma`, or why the chosen one cannot run there.
    pub fn estimator_for(&self, gamma: f64) -> Result<Estimator, ConfigError> {
        match self.estimator {
            None if gamma < 1.0 => Ok(Estimator::DualDice),
            None => Ok(Estimator::NormalizedDice),
            Some(Estimator::DualDice) if gamma >= 1.0 => Err(
                "`neural.ratio.estimator`: \"dual-dice\" needs `neural.gamma` < 1 (its (1−γ) initial-state term vanishes at γ = 1); use \"normalized-dice\" (the default at γ = 1) or \"gradient-dice\"".into(),
            ),
            Some(e) => Ok(e),
        }
    }
}

/// π_R's actions at `states` (rows of `od`), `k` per state, as network units.
fn policy_actions(
    pi_r: &Mlp,
    states: &[f32],
    od: usize,
    ad: usize,
    k: usize,
    seed: u64,
    dev: &burn::tensor::Device,
) -> Vec<f32> {
    let n = states.len() / od.max(1);
    let mut g = rng(seed);
    let mut out = Vec::with_capacity(n * k * ad);
    for chunk in states.chunks(4096 * od) {
        let m = chunk.len() / od;
        let rep: Vec<f32> = (0..m)
            .flat_map(|i| std::iter::repeat_n(&chunk[i * od..(i + 1) * od], k).flatten().copied())
            .collect();
        let eps = tensor2(normal(m * k * ad, &mut g), [m * k, ad], dev);
        let (a, _) = sample(pi_r, tensor2(rep, [m * k, od], dev), eps, ad);
        out.extend(host(a));
    }
    out
}

fn features(s: &[f32], a: &[f32]) -> Vec<f32> {
    s.iter().chain(a).copied().collect()
}

/// w_R at every transition of `p` and a summary for the job's result.
pub(super) fn train(
    c: &RatioConfig,
    gamma: f64,
    seed: u64,
    p: &Prepared,
    pi_r: &Mlp,
    ctx: &mut dyn TrainContext,
) -> Result<(Vec<f32>, Value), TrainError> {
    let estimator = c.estimator_for(gamma)?;
    let (od, ad, k) = (p.od, p.ad, c.samples);
    let n = p.c.len();
    let plain = ctx.device();
    let next_a = policy_actions(pi_r, &p.s2, od, ad, k, derive(seed, 1), &plain);
    let init_s: Vec<f32> = p
        .initial
        .iter()
        .flat_map(|&j| p.s[j * od..(j + 1) * od].to_vec())
        .collect();
    let init_a = policy_actions(pi_r, &init_s, od, ad, k, derive(seed, 2), &plain);
    let pair = |s: &[f32], a: &[f32], j: usize, w: f32| (features(s, &a[j * ad..(j + 1) * ad]), w);
    let data: Vec<Transition> = (0..n)
        .map(|i| {
            let s2 = &p.s2[i * od..(i + 1) * od];
            Transition {
                x: features(&p.s[i * od..(i + 1) * od], &p.a[i * ad..(i + 1) * ad]),
                next: (0..k)
                    .map(|j| pair(s2, &next_a, i * k + j, p.mask[i] / k as f32))
                    .collect(),
            }
        })
        .collect();
    let initial: Vec<Transition> = (0..p.initial.len())
        .map(|j| {
            let s0 = &init_s[j * od..(j + 1) * od];
            Transition {
                x: Vec::new(),
                next: (0..k).map(|m| pair(s0, &init_a, j * k + m, 1.0 / k as f32)).collect(),
            }
        })
        .collect();
    let settings = Settings {
        estimator,
        gamma,
        hidden: c.hidden,
        steps: c.steps,
        batch: c.batch_size,
        lr: c.lr,
        norm_weight: c.norm_weight,
        zeta_lr_scale: c.zeta_lr_scale.unwrap_or(estimator.default_zeta_lr_scale()),
        seed: derive(seed, 3),
    };
    let mut learner = Learner::new(settings, od + ad, &plain);
    if let Some(bytes) = ctx.load_checkpoint()? {
        learner = learner.decode(&bytes)?;
    }
    while learner.step < c.steps {
        if let Some(stop) = ctx.stop_requested() {
            if stop == Stop::Shutdown {
                ctx.save_checkpoint("ratio", learner.step, learner.encode()?, false)?;
            }
            return Err(TrainError::Stopped(stop));
        }
        let l = learner.step(&data, &initial);
        if !(l.zeta.is_finite() && l.nu.is_finite()) {
            return Err(TrainError::Compute(format!(
                "the ratio estimator diverged at step {} (losses {} / {}); lower `neural.ratio.lr`",
                learner.step, l.zeta, l.nu
            )));
        }
        let scalars = [("zeta_loss".to_string(), l.zeta), ("nu_loss".to_string(), l.nu)].into();
        cadence(ctx, "ratio", learner.step, c.steps, &scalars, || learner.encode())?;
    }
    ctx.save_checkpoint("ratio", learner.step, learner.encode()?, true)?;
    let query: Vec<&[f32]> = data.iter().map(|t| &t.x[..]).collect();
    let raw = learner.query(&query, &plain);
    let clipped = raw
        .iter()
        .filter(|w| **w < 0.0 || (c.max_ratio > 0.0 && f64::from(**w) > c.max_ratio))
        .count();
    let w: Vec<f32> = raw
        .iter()
        .map(|w| {
            let w = w.max(0.0);
            if c.max_ratio > 0.0 {
                w.min(c.max_ratio as f32)
            } else {
                w
            }
        })
        .collect();
    let summary = summary(&w, p, estimator, learner.step, clipped);
    Ok((w, summary))
}

/// What the ratio says about π_R: its mass, spread, and the reward and cost of d^{π_R} next to
/// the data's (self-normalized weighted means, data units).
fn summary(w: &[f32], p: &Prepared, estimator: Estimator, steps: u64, clipped: usize) -> Value {
    let n = w.len().max(1) as f64;
    let sum: f64 = w.iter().map(|x| f64::from(*x)).sum();
    let sq: f64 = w.iter().map(|x| f64::from(*x).powi(2)).sum();
    let wmean = |v: &[f32]| w.iter().zip(v).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum::<f64>() / sum.max(1e-12);
    let mean = |v: &[f32]| v.iter().map(|x| f64::from(*x)).sum::<f64>() / n;
    json!({
        "estimator": estimator,
        "steps": steps,
        "mean": sum / n,
        "max": w.iter().fold(0.0f32, |m, x| m.max(*x)),
        "effective_sample_fraction": if sq > 0.0 { sum * sum / (n * sq) } else { 0.0 },
        "clipped": clipped,
        "reward_estimate": wmean(&p.r) * p.r_scale,
        "cost_estimate": wmean(&p.c),
        "data_reward": mean(&p.r) * p.r_scale,
        "data_cost": mean(&p.c),
    })
}
