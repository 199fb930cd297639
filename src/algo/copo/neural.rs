//! COPO on continuous datasets (docs/algorithms/copo.md): the discounted Fenchel–Rockafellar
//! dual with neural Q_c, a spectrally projected 1-Lipschitz Kantorovich critic g (WE), scalars
//! λ = softplus(l) and ν, and a tanh-Gaussian actor. One step:
//!
//!   e = γ·mask·Q_c(s', a'~π) − Q_c(s, a) − λ·c − ν,   u = e − α_W·g(s, a)   (α_W = 0 for f-divergences)
//!   J = −α_W·E_{d^R}[g] − σ·E_m[φ*(u/σ)] − λβ − ν − (1−γ)·E_{s0}[Q_c(s0, π)]
//!
//! with the WE sign corrected (docs/algorithms/copo.md), m = d^D (entropy relative to the data: the only
//! choice estimable from samples), (σ, φ*) = (α_H, exp(·−1)) for WE and (α, f_*) for the
//! f-divergences. The critic variables ascend J (Adam), g is projected to ‖W‖₂ ≤ 1 per layer
//! after each step; every `actor_every` steps the actor descends J with the critic frozen,
//! i.e. minimizes −E[sg(φ*'(u/σ))·γ·mask·Q_c(s', π(s'))] − (1−γ)·E[Q_c(s0, π(s0))].
//!
//! With `critic_input: "state"` Q_c reads the state only (no actor in the dual; see
//! `CriticInput`) and π is extracted by weighted behaviour cloning. The projection itself is
//! Algorithm 1's last stage: w_R comes from `staged` (≡ 1 for reward-optimal data).

use std::collections::BTreeMap;

use burn::module::{Module, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::softplus;
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::prepared::{Batch, Prepared, cadence, draw, mass_figures};
use super::tabular::Distance;
use crate::algo::baselines::mlp_serving::{GaussianMode, GaussianSpec, MlpServing, NetworkSpec};
use crate::algo::checkpoint;
use crate::algo::config::deep_merge;
use crate::algo::nn::fasttrain::learner::load_burn_optimizer;
use crate::algo::nn::gaussian_actor::{self, actor_outputs, sample};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::nn::{host, normal, tensor2};
use crate::algo::{Artifact, Stop, TrainContext, TrainError};
use crate::rng::{Rng, rng};

pub use super::neural_config::{
    ActorDistribution, ActorFit, CriticInput, Extraction, NeuralConfig, Projection, defaults, episode_defaults,
};

/// The dual's objective parameters shared with the tabular solver.
#[derive(Debug, Clone, Copy)]
pub struct Objective {
    pub distance: Distance,
    pub alpha_w: f64,
    /// σ: α_H (WE) or α (f-divergences).
    pub scale: f64,
    pub budget: f64,
    /// Confidence level of the reported cost upper bound.
    pub confidence: f64,
}

/// Q_c and the Kantorovich critic g, both on [normalized s, scaled a].
#[derive(Module, Debug)]
pub struct Critic {
    pub q: Mlp,
    pub g: Mlp,
}

#[derive(Module, Debug)]
pub struct Scalars {
    pub lambda_raw: Param<Tensor<1>>,
    pub nu: Param<Tensor<1>>,
}

fn scalar_param(v: f32, g: &mut Rng, dev: &Device) -> Param<Tensor<1>> {
    Param::initialized(
        ParamId::from(g.random::<u64>()),
        Tensor::from_data(TensorData::new(vec![v], [1]), dev),
    )
    .set_require_grad(true)
}

/// φ*(y) as a tensor (the f-divergence conjugates; exp clipped as the tabular solver does).
fn conj_tensor(distance: Distance, y: Tensor<2>) -> Tensor<2> {
    match distance {
        Distance::WassersteinEntropy | Distance::Kl => (y.clamp_max(11.0) - 1.0).exp(),
        Distance::Chi2 => {
            let yc = y.clamp_min(-1.0);
            yc.clone() + yc.powi_scalar(2) * 0.5
        }
        Distance::SoftChi2 => {
            let neg = y.clone().clamp_max(0.0).exp() - 1.0;
            let pos = y.clamp_min(0.0);
            pos.clone() + pos.powi_scalar(2) * 0.5 + neg
        }
    }
}

/// Pieces of one evaluation of the dual on a batch.
struct Dual {
    j: Tensor<1>,
    /// u/σ per sample (for the actor's weights φ*'(u/σ)).
    y: Tensor<2>,
    lambda: Tensor<1>,
    /// Q_c(s, a) per sample.
    q_sa: Tensor<2>,
}

#[allow(clippy::too_many_arguments)]
fn dual(
    o: &Objective,
    gamma: f64,
    critic: &Critic,
    scalars: &Scalars,
    b: &Batch,
    a2: Option<Tensor<2>>,
    a0: Option<Tensor<2>>,
) -> Dual {
    let (q_sa, q_s2, q_0) = match (a2, a0) {
        (Some(a2), Some(a0)) => (
            critic.q.forward(Tensor::cat(vec![b.s.clone(), b.a.clone()], 1)),
            critic.q.forward(Tensor::cat(vec![b.s2.clone(), a2], 1)),
            critic.q.forward(Tensor::cat(vec![b.s0.clone(), a0], 1)),
        ),
        // Q_c(s): the actor does not enter the dual.
        _ => (
            critic.q.forward(b.s.clone()),
            critic.q.forward(b.s2.clone()),
            critic.q.forward(b.s0.clone()),
        ),
    };
    let lambda = softplus(scalars.lambda_raw.val(), 1.0);
    let nu = scalars.nu.val();
    let [n, _] = q_sa.dims();
    let lam2 = lambda.clone().reshape([1, 1]).expand([n, 1]);
    let nu2 = nu.clone().reshape([1, 1]).expand([n, 1]);
    let mut u = q_s2 * b.mask.clone() * gamma - q_sa.clone() - lam2 * b.c.clone() - nu2;
    let mut j = lambda.clone() * -o.budget - nu - q_0.mean() * (1.0 - gamma);
    // E_{d^R}[h] = Σ w_R·h / Σ w_R within the batch: WE weights only its W1 term
    // (the entropy is relative to m = d^D), the f-divergences weight everything.
    let wmean = |h: Tensor<2>| match &b.w {
        Some(w) => (h * w.clone()).sum() / (w.clone().sum() + 1e-6),
        None => h.mean(),
    };
    if o.distance == Distance::WassersteinEntropy {
        let g = critic.g.forward(Tensor::cat(vec![b.s.clone(), b.a.clone()], 1));
        j = j - wmean(g.clone()) * o.alpha_w;
        u = u - g * o.alpha_w;
        let y = u / o.scale;
        j = j - conj_tensor(o.distance, y.clone()).mean() * o.scale;
        return Dual { j, y, lambda, q_sa };
    }
    let y = u / o.scale;
    j = j - wmean(conj_tensor(o.distance, y.clone())) * o.scale;
    Dual { j, y, lambda, q_sa }
}

/// d*/d^D of one sample from u/σ: φ*'(u/σ) relative to the dual's base measure, which is d^D
/// for WE's entropy and d^R = w_R·d^D for the f-divergences.
fn density(o: &Objective, y: f32, w_r: Option<f32>) -> f64 {
    let base = o.distance.conj(f64::from(y)).1;
    match (o.distance, w_r) {
        (Distance::WassersteinEntropy, _) | (_, None) => base,
        (_, Some(w)) => base * f64::from(w),
    }
}

#[derive(Serialize, Deserialize)]
struct State {
    step: u64,
    rng: Rng,
    power: Vec<Vec<f32>>,
    scalars: BTreeMap<String, f64>,
}

struct Nets {
    actor: Mlp,
    critic: Critic,
    scalars: Scalars,
    actor_optim: ModuleOptimizer,
    critic_optim: ModuleOptimizer,
    scalar_optim: ModuleOptimizer,
}

pub(super) fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

impl Nets {
    fn encode(&self, st: &State) -> Result<Vec<u8>, TrainError> {
        let (a, c, s) = (
            checkpoint::module_bytes(&self.actor)?,
            checkpoint::module_bytes(&self.critic)?,
            checkpoint::module_bytes(&self.scalars)?,
        );
        let oa = self.actor_optim.into_bytes().map_err(compute)?;
        let oc = self.critic_optim.into_bytes().map_err(compute)?;
        let os = self.scalar_optim.into_bytes().map_err(compute)?;
        checkpoint::encode(
            st,
            &[
                ("actor", &a[..]),
                ("critic", &c[..]),
                ("scalars", &s[..]),
                ("actor_optim", &oa[..]),
                ("critic_optim", &oc[..]),
                ("scalar_optim", &os[..]),
            ],
        )
    }

    fn decode(self, bytes: &[u8]) -> Result<(Self, State), TrainError> {
        let (st, blobs): (State, _) = checkpoint::decode(bytes)?;
        let b = |name| checkpoint::blob(&blobs, name);
        let opt = |o, name| load_burn_optimizer(o, b(name)?, name);
        Ok((
            Self {
                actor: checkpoint::load_module(self.actor, b("actor")?)?,
                critic: checkpoint::load_module(self.critic, b("critic")?)?,
                scalars: checkpoint::load_module(self.scalars, b("scalars")?)?,
                actor_optim: opt(self.actor_optim, "actor_optim")?,
                critic_optim: opt(self.critic_optim, "critic_optim")?,
                scalar_optim: opt(self.scalar_optim, "scalar_optim")?,
            },
            st,
        ))
    }
}

/// Everything the `copo` job needs from a neural run.
pub struct Outcome {
    pub artifact: Artifact,
    pub result: Value,
    /// E_{d*}[c] per step (also `result.cost_estimate`).
    pub cost_estimate: f64,
}

/// The servable tanh-Gaussian actor with its cost estimate in the manifest.
pub(super) fn actor_artifact(
    actor: Mlp,
    c: &NeuralConfig,
    p: &Prepared,
    stochastic: bool,
    cost_estimate: f64,
) -> Result<Artifact, TrainError> {
    let weights = actor.into_record().into_bytes().map_err(compute)?;
    let mode = if stochastic {
        GaussianMode::Stochastic
    } else {
        GaussianMode::Deterministic
    };
    let spec = MlpServing {
        encoding: p.enc.clone(),
        network: NetworkSpec {
            hidden: c.hidden,
            layers: c.layers,
            activation: Activation::Relu,
            gaussian: Some(GaussianSpec {
                mode,
                log_std_min: -5.0,
                log_std_max: 2.0,
                squash: c.actor_distribution.squash(),
                components: c.actor_components,
            }),
        },
        cost_gate: None,
    };
    let mut serving = serde_json::to_value(spec).map_err(compute)?;
    if let Some(m) = serving.as_object_mut() {
        m.insert("cost_estimate".into(), json!(cost_estimate));
    }
    Ok(Artifact {
        files: vec![("policy.bpk".into(), weights.to_vec())],
        serving,
    })
}

/// Trains neural COPO on the prepared data (w_R from `p.w_r`, ≡ 1 when absent) and returns
/// the servable actor and the result block.
pub(super) fn train(
    c: &NeuralConfig,
    o: &Objective,
    seed: u64,
    policy_stochastic: bool,
    budget_source: &str,
    p: &Prepared,
    ctx: &mut dyn TrainContext,
) -> Result<Outcome, TrainError> {
    let (od, ad, h) = (p.od, p.ad, c.hidden);
    let dev: Device = ctx.device().autodiff();
    let mut g = rng(seed);
    let relu = Activation::Relu;
    let state_only = c.critic_input == CriticInput::State;
    let lambda_raw = (c.lambda_init.exp() - 1.0).max(1e-12).ln() as f32; // softplus⁻¹
    let mut nets = Nets {
        actor: Mlp::new(
            od,
            h,
            c.layers,
            actor_outputs(ad, c.actor_components),
            relu,
            &mut g,
            &dev,
        ),
        critic: Critic {
            q: Mlp::new(
                if state_only { od } else { od + ad },
                h,
                c.layers,
                1,
                relu,
                &mut g,
                &dev,
            ),
            g: Mlp::new(od + ad, h, c.layers, 1, relu, &mut g, &dev),
        },
        scalars: Scalars {
            lambda_raw: scalar_param(lambda_raw, &mut g, &dev),
            nu: scalar_param(0.0, &mut g, &dev),
        },
        actor_optim: AdamConfig::new().init(),
        critic_optim: AdamConfig::new().init(),
        scalar_optim: AdamConfig::new().init(),
    };
    let mut st = State {
        step: 0,
        rng: g,
        power: Vec::new(),
        scalars: BTreeMap::new(),
    };
    if let Some(bytes) = ctx.load_checkpoint()? {
        (nets, st) = nets.decode(&bytes)?;
    }
    let uses_g = o.distance == Distance::WassersteinEntropy;
    if uses_g && st.step == 0 {
        // Start inside the constraint set (many iterations once; one per step afterwards).
        let (gnet, _) = nets.critic.g.spectral_project(&mut st.power, 50);
        nets.critic.g = gnet;
    }
    let gamma = c.gamma;
    while st.step < c.steps {
        if let Some(stop) = ctx.stop_requested() {
            if stop == Stop::Shutdown {
                ctx.save_checkpoint("projection", st.step, nets.encode(&st)?, false)?;
            }
            return Err(TrainError::Stopped(stop));
        }
        let b = draw(p, c.batch_size, &mut st.rng, &dev);
        let costs: Vec<f32> = b.idx.iter().map(|&i| p.c[i]).collect();
        // Critic ascent: the actor's samples enter as constants.
        let (a2, a0) = if state_only {
            (None, None)
        } else {
            let (a2, _) = sample(&nets.actor, b.s2.clone(), b.eps2.clone(), ad);
            let (a0, _) = sample(&nets.actor, b.s0.clone(), b.eps0.clone(), ad);
            (Some(a2.detach()), Some(a0.detach()))
        };
        let du = dual(o, gamma, &nets.critic, &nets.scalars, &b, a2, a0);
        let j_value = f64::from(du.j.clone().into_scalar::<f32>());
        if !j_value.is_finite() {
            return Err(TrainError::Compute(format!(
                "the dual diverged at step {} (J = {j_value}); lower the learning rates",
                st.step
            )));
        }
        let mut grads = du.j.clone().neg().backward();
        let gc = GradientsParams::from_module(&mut grads, &nets.critic);
        let gs = GradientsParams::from_module(&mut grads, &nets.scalars);
        let y = host(du.y.detach());
        let lambda = f64::from(du.lambda.into_scalar::<f32>());
        nets.critic = nets.critic_optim.step(c.lr_critic, nets.critic, gc);
        nets.scalars = nets.scalar_optim.step(c.lr_scalars, nets.scalars, gs);
        let mut sigma_g = 0.0;
        if uses_g {
            let (gnet, s) = nets.critic.g.spectral_project(&mut st.power, c.power_iterations);
            nets.critic.g = gnet;
            sigma_g = s;
        }
        // d*/d^D per sample and the batch's cost under d*.
        let wt: Vec<f32> = y
            .iter()
            .enumerate()
            .map(|(k, v)| density(o, *v, b.w_host.as_ref().map(|w| w[k])) as f32)
            .collect();
        let wsum: f64 = wt.iter().map(|w| f64::from(*w)).sum();
        let cost = wt.iter().zip(&costs).map(|(w, c)| f64::from(w * c)).sum::<f64>() / wsum.max(1e-12);
        let mut actor_loss = f64::NAN;
        if st.step.is_multiple_of(c.actor_every) {
            let n = c.batch_size;
            let w = tensor2(wt.clone(), [n, 1], &dev);
            let mut loss = match c.policy_extraction {
                Extraction::Dual => {
                    let (a2, logp2) = sample(&nets.actor, b.s2.clone(), b.eps2.clone(), ad);
                    let (a0, _) = sample(&nets.actor, b.s0.clone(), b.eps0.clone(), ad);
                    let q2 = nets.critic.q.forward(Tensor::cat(vec![b.s2.clone(), a2], 1));
                    let q0 = nets.critic.q.forward(Tensor::cat(vec![b.s0.clone(), a0], 1));
                    let l = (w * b.mask.clone() * q2).mean().neg() * gamma - q0.mean() * (1.0 - gamma);
                    if c.entropy_bonus > 0.0 {
                        l + logp2.mean() * c.entropy_bonus
                    } else {
                        l
                    }
                }
                Extraction::WeightedBc => (w * fit_loss(c, &nets.actor, b.s.clone(), b.a.clone(), ad)).mean(),
            };
            if c.entropy_bonus > 0.0 && c.policy_extraction == Extraction::WeightedBc {
                let (_, logp) = sample(&nets.actor, b.s.clone(), b.eps2.clone(), ad);
                loss = loss + logp.mean() * c.entropy_bonus;
            }
            actor_loss = f64::from(loss.clone().into_scalar::<f32>());
            let mut grads = loss.backward();
            let ga = GradientsParams::from_module(&mut grads, &nets.actor);
            nets.actor = nets.actor_optim.step(c.lr_actor, nets.actor, ga);
        }
        st.step += 1;
        st.scalars = BTreeMap::from([
            ("dual".to_string(), j_value),
            ("lambda".to_string(), lambda),
            ("cost".to_string(), cost),
            ("mass".to_string(), wsum / wt.len() as f64),
            ("sigma_g".to_string(), f64::from(sigma_g)),
        ]);
        if actor_loss.is_finite() {
            st.scalars.insert("actor_loss".into(), actor_loss);
        }
        cadence(ctx, "projection", st.step, c.steps, &st.scalars, || nets.encode(&st))?;
    }
    ctx.save_checkpoint("projection", st.step, nets.encode(&st)?, true)?;

    // The cost and mass of d* over the whole dataset, on the plain device (fixed noise seed).
    let plain = ctx.device();
    let (actor, critic, scalars) = (nets.actor.valid(), nets.critic.valid(), nets.scalars.valid());
    let mut eg = rng(seed ^ 0xc0_90);
    let (mut wsum, mut wc, mut n) = (0.0f64, 0.0f64, 0usize);
    let (mut ws, mut cs) = (Vec::with_capacity(p.c.len()), Vec::with_capacity(p.c.len()));
    let mut qs = Vec::with_capacity(p.c.len());
    let chunk = 4096;
    let total = p.c.len();
    let mut i = 0;
    while i < total {
        let m = chunk.min(total - i);
        let s = tensor2(p.s[i * od..(i + m) * od].to_vec(), [m, od], &plain);
        let s2 = tensor2(p.s2[i * od..(i + m) * od].to_vec(), [m, od], &plain);
        let j0: Vec<f32> = (0..m)
            .flat_map(|_| {
                let j = p.initial[eg.random_range(0..p.initial.len())];
                p.s[j * od..(j + 1) * od].to_vec()
            })
            .collect();
        let b = Batch {
            s,
            a: tensor2(p.a[i * ad..(i + m) * ad].to_vec(), [m, ad], &plain),
            r: tensor2(p.r[i..i + m].to_vec(), [m, 1], &plain),
            c: tensor2(p.c[i..i + m].to_vec(), [m, 1], &plain),
            w: p.w_r.as_ref().map(|w| tensor2(w[i..i + m].to_vec(), [m, 1], &plain)),
            w_host: None,
            s2: s2.clone(),
            mask: tensor2(p.mask[i..i + m].to_vec(), [m, 1], &plain),
            s0: tensor2(j0, [m, od], &plain),
            eps2: tensor2(normal(m * ad, &mut eg), [m, ad], &plain),
            eps0: tensor2(normal(m * ad, &mut eg), [m, ad], &plain),
            idx: Vec::new(),
        };
        let (a2, a0) = if state_only {
            (None, None)
        } else {
            let (a2, _) = sample(&actor, b.s2.clone(), b.eps2.clone(), ad);
            let (a0, _) = sample(&actor, b.s0.clone(), b.eps0.clone(), ad);
            (Some(a2), Some(a0))
        };
        let du = dual(o, gamma, &critic, &scalars, &b, a2, a0);
        qs.extend(host(du.q_sa).iter().map(|q| f64::from(*q)));
        for (k, (y, c)) in host(du.y).iter().zip(&p.c[i..i + m]).enumerate() {
            let w = density(o, *y, p.w_r.as_ref().map(|w| w[i + k]));
            wsum += w;
            wc += w * f64::from(*c);
            ws.push(w);
            cs.push(f64::from(*c));
        }
        n += m;
        i += m;
    }
    let cost_estimate = wc / wsum.max(1e-12);
    let bound = super::bound::weighted_cost_upper_bound(&ws, &cs, o.confidence);
    let mut result = json!({
            "solver": "neural",
            "budget": o.budget,
            "budget_source": budget_source,
            "distance": o.distance,
            "entropy_base": "data",
            "gamma": gamma,
            "policy_extraction": c.policy_extraction,
            "critic_input": c.critic_input,
            "lambda": st.scalars.get("lambda"),
            "dual": st.scalars.get("dual"),
            "critic_sigma": st.scalars.get("sigma_g"),
            "cost_estimate": cost_estimate,
            "cost_upper_bound": bound.upper,
            "confidence": bound.confidence,
            "mass": wsum / n.max(1) as f64,
            "reward_optimal_data": p.w_r.is_none(),
            "transitions": total,
    });
    deep_merge(&mut result, mass_figures(p, gamma, &ws, cost_estimate, Some(&qs)));
    Ok(Outcome {
        artifact: actor_artifact(actor, c, p, policy_stochastic, cost_estimate)?,
        result,
        cost_estimate,
    })
}

/// The per-sample loss [b, 1] that fits the actor to the actions `a` (the caller weights and
/// averages it): −log π(a|s), or the served mean's squared error plus −log π(a|s) at that
/// mean held fixed (`ActorFit`).
pub(super) fn fit_loss(c: &NeuralConfig, actor: &Mlp, s: Tensor<2>, a: Tensor<2>, ad: usize) -> Tensor<2> {
    gaussian_actor::fit_loss(c.actor_distribution, c.actor_fit, c.actor_components, actor, s, a, ad)
}
