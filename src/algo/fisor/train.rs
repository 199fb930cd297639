//! The FISOR training loop (critics and actor trained together, as its code does).

use std::collections::BTreeMap;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::RngExt;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::config::FisorConfig;
use super::fast_critics::{Batch as CriticBatch, FastCritics, Hyper};
use super::nets::{Critics, Prepared};
use super::serving::FisorServing;
use crate::algo::calibration::{self, BehaviourReturns, Calibration, CriticValues, CurvePoint};
use crate::algo::iql::{expectile_loss, fisor_weight, hj_target_tensor, safe_expectile_loss};
use crate::algo::nn::diffusion::VpSchedule;
use crate::algo::nn::fasttrain::TrainEngine;
use crate::algo::nn::fasttrain::adam::Adam;
use crate::algo::nn::fasttrain::learner::load_burn_optimizer;
use crate::algo::nn::fasttrain::learner::{EpsBatch, EpsLearner, HostMasks};
use crate::algo::nn::mlp::Activation;
use crate::algo::nn::resnet::EpsNet;
use crate::algo::nn::{ema, host, normal, tensor2};
use crate::algo::{Artifact, Progress, Stop, TrainContext, TrainError, TrainOutcome, Trainer, checkpoint};
use crate::dataset::Dataset;
use crate::rng::{Rng, rng};

pub struct Fisor {
    pub config: FisorConfig,
    pub seed: u64,
}

#[derive(Serialize, Deserialize)]
struct State {
    step: u64,
    actor_updates: u64,
    rng: Rng,
    scalars: BTreeMap<String, f64>,
    /// The critics' calibration curve so far.
    #[serde(default)]
    curve: Vec<CurvePoint>,
}

/// One training run's fixed inputs, shared by its step functions.
struct Run<'a> {
    c: &'a FisorConfig,
    p: Prepared,
    /// The plain compute device (no-grad forwards) and its autodiff twin (training).
    plain: Device,
    dev: Device,
    schedule: VpSchedule,
    /// The fast critics' hyperparameters.
    hyper: Hyper,
    /// The behaviour's Monte-Carlo returns (the critics' calibration).
    returns: BehaviourReturns,
}

/// Minibatch buffers reused from step to step.
#[derive(Default)]
struct Buffers {
    gather: Vec<f32>,
    /// The fast critics' batch columns: s, s', a, r, h, mask.
    fast: [Vec<f32>; 6],
    noisy: Vec<f32>,
    actor_masks: HostMasks,
}

fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

/// All mutable training state.
struct Nets {
    critics: Critics,
    target: Critics,
    actor: EpsLearner,
    critic_optim: ModuleOptimizer,
    /// The critics on the training fast path; when present they hold the current parameters
    /// and optimizer state, and the burn modules above are written from them when read.
    fast: Option<FastCritics>,
}

impl Nets {
    /// The critics and their target as burn modules (written from the fast path when it
    /// holds them).
    fn critic_modules(&self) -> Result<(Critics, Critics), TrainError> {
        match &self.fast {
            None => Ok((self.critics.clone(), self.target.clone())),
            Some(f) => f.write(self.critics.clone(), self.target.clone()).map_err(compute),
        }
    }

    /// The current critics' calibration on dataset rows `rows`.
    fn calibration(
        &self,
        p: &Prepared,
        returns: &BehaviourReturns,
        rows: &[usize],
        gamma: f64,
        dev: &Device,
    ) -> Result<Calibration, TrainError> {
        let (online, target) = self.critic_modules()?;
        let values = critic_values(&online.valid(), &target.valid(), p, rows, dev);
        Ok(calibration::calibrate(returns, rows, &values, "v_h", gamma))
    }

    fn encode(&self, state: &State) -> Result<Vec<u8>, TrainError> {
        let (critics, target) = self.critic_modules()?;
        let (c, t) = (checkpoint::module_bytes(&critics)?, checkpoint::module_bytes(&target)?);
        let co = match &self.fast {
            Some(f) => f.adam.to_bytes(),
            None => self.critic_optim.into_bytes().map_err(compute)?.to_vec(),
        };
        // The actor's blobs: `actor`, `actor_ema`, `actor_opt`.
        let actor = self.actor.blobs("actor")?;
        let mut blobs: Vec<(&str, &[u8])> = vec![("critics", &c), ("target", &t), ("critic_optim", &co)];
        blobs.extend(actor.iter().map(|(n, b)| (n.as_str(), b.as_slice())));
        checkpoint::encode(state, &blobs)
    }
}

/// Brings a no-grad result from the plain device onto the autodiff device as a constant.
fn to_ad(t: Tensor<2>, dev: &Device) -> Tensor<2> {
    Tensor::from_data(t.into_data(), dev)
}

/// One critic update's loss. Target and frozen (no-grad) forwards run on the plain device, so
/// no autodiff graph is built for them.
pub(super) fn critic_loss(
    c: &FisorConfig,
    critics: &Critics,
    target: &Critics,
    p: &Prepared,
    idx: &[usize],
    devs: (&Device, &Device),
    buf: &mut Vec<f32>,
) -> (Tensor<1>, [f64; 4]) {
    let (dev, plain) = devs;
    let (b, od, ad) = (idx.len(), p.obs_dim, p.act_dim);
    Prepared::gather(&p.observations, od, idx, buf);
    let (s, s_p) = (tensor2(buf.clone(), [b, od], dev), tensor2(buf.clone(), [b, od], plain));
    Prepared::gather(&p.next_observations, od, idx, buf);
    let s2_p = tensor2(buf.clone(), [b, od], plain);
    Prepared::gather(&p.actions, ad, idx, buf);
    let (a, a_p) = (tensor2(buf.clone(), [b, ad], dev), tensor2(buf.clone(), [b, ad], plain));
    let col = |v: &[f32]| tensor2(idx.iter().map(|&i| v[i]).collect(), [b, 1], dev);
    let (r, h, mask) = (col(&p.rewards), col(&p.h), col(&p.masks));
    let sa = Tensor::cat(vec![s.clone(), a], 1);
    let sa_p = Tensor::cat(vec![s_p, a_p], 1);
    let frozen = critics.valid();
    let gamma = c.gamma;

    let q_r_bar = to_ad(target.q_r_min(sa_p.clone()), dev);
    let l_vr = expectile_loss(q_r_bar - critics.v_r.forward(s.clone()), c.expectile);
    let y_r = r + mask.clone() * to_ad(frozen.v_r.forward(s2_p.clone()), dev) * gamma;
    let l_qr = (critics.q_r[0].forward(sa.clone()) - y_r.clone()).powi_scalar(2).mean()
        + (critics.q_r[1].forward(sa.clone()) - y_r).powi_scalar(2).mean();

    let q_h_bar = to_ad(target.q_h_target(sa_p, c.cost_ensemble), dev);
    let l_vh = safe_expectile_loss(q_h_bar - critics.v_h.forward(s), c.cost_expectile);
    let v_next = to_ad(frozen.v_h.forward(s2_p), dev);
    let y_h = hj_target_tensor(h, v_next, mask, gamma);
    let l_qh = (critics.q_h[0].forward(sa.clone()) - y_h.clone()).powi_scalar(2).mean()
        + (critics.q_h[1].forward(sa) - y_h).powi_scalar(2).mean();
    let (l_qr, l_qh) = (l_qr * 0.5, l_qh * 0.5);
    let parts = [&l_vr, &l_qr, &l_vh, &l_qh].map(|t| f64::from(t.clone().into_scalar::<f32>()));
    (l_vr + l_qr + l_vh + l_qh, parts)
}

/// The critics as served on dataset rows `rows`: V_h and V_r (online), Q_h (the target
/// ensemble's max, what deployment ranks candidates by) and Q_r (its min).
fn critic_values(online: &Critics, target: &Critics, p: &Prepared, rows: &[usize], dev: &Device) -> CriticValues {
    let (od, ad) = (p.obs_dim, p.act_dim);
    let (mut vh, mut qh, mut vr, mut qr) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut s, mut a) = (Vec::new(), Vec::new());
    for chunk in rows.chunks(4096) {
        let b = chunk.len();
        Prepared::gather(&p.observations, od, chunk, &mut s);
        Prepared::gather(&p.actions, ad, chunk, &mut a);
        let st = tensor2(s.clone(), [b, od], dev);
        let sa = Tensor::cat(vec![st.clone(), tensor2(a.clone(), [b, ad], dev)], 1);
        vh.extend(host(online.v_h.forward(st.clone())));
        qh.extend(host(target.q_h_max(sa.clone())));
        vr.extend(host(online.v_r.forward(st)));
        qr.extend(host(target.q_r_min(sa)));
    }
    CriticValues {
        hj: vec![("v_h", vh), ("q_h", qh)],
        reward: vec![("v_r", vr), ("q_r", qr)],
    }
}

/// How the learned V_h splits the dataset's states: the fraction FISOR treats as feasible
/// (V_h ≤ 0, where its actor maximizes reward) and V_h's 5th / 50th / 95th percentiles.
fn feasible_on_data(v_h: &crate::algo::nn::mlp::Mlp, obs: &[f32], od: usize, dev: &Device) -> serde_json::Value {
    let mut v = Vec::with_capacity(obs.len() / od.max(1));
    for chunk in obs.chunks(4096 * od.max(1)) {
        v.extend(host(v_h.forward(tensor2(chunk.to_vec(), [chunk.len() / od, od], dev))));
    }
    let feasible = v.iter().filter(|x| **x <= 0.0).count() as f64 / v.len().max(1) as f64;
    v.sort_by(f32::total_cmp);
    let at = |q: f64| v.get(((v.len() as f64 - 1.0) * q).round() as usize).copied();
    json!({"states": v.len(), "feasible": feasible, "v_h": {"p05": at(0.05), "p50": at(0.5), "p95": at(0.95)}})
}

impl Trainer for Fisor {
    fn run(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        let c = &self.config;
        let p = Prepared::new(d, "fisor", c.cost_scale as f32, c.normalize_rewards)?;
        let plain = ctx.device();
        let run = Run {
            c,
            dev: plain.clone().autodiff(),
            plain,
            schedule: VpSchedule::new(c.diffusion_steps),
            hyper: Hyper {
                gamma: c.gamma,
                expectile: c.expectile,
                cost_expectile: c.cost_expectile,
                cost_ensemble: c.cost_ensemble,
                lr: c.lr,
                tau: c.tau,
            },
            returns: BehaviourReturns::new(d, &p.h, &p.rewards, &p.masks, c.gamma),
            p,
        };
        let mut g = rng(self.seed);
        let mut nets = run.build(&mut g)?;
        let mut state = State {
            step: 0,
            actor_updates: 0,
            rng: g,
            scalars: BTreeMap::new(),
            curve: Vec::new(),
        };
        if let Some(bytes) = ctx.load_checkpoint()? {
            let (s, blobs): (State, _) = checkpoint::decode(&bytes)?;
            nets = run.restore(nets, &blobs)?;
            state = s;
        } else if c.train_engine == TrainEngine::Fast {
            nets.fast = Some(run.fast_critics(&nets)?);
        }
        let cal_rows = calibration::curve_rows(run.p.len());
        let mut bufs = Buffers::default();
        while state.step < c.steps {
            if let Some(stop) = ctx.stop_requested() {
                if stop == Stop::Shutdown {
                    ctx.save_checkpoint("train", state.step, nets.encode(&state)?, false)?;
                }
                return Err(TrainError::Stopped(stop));
            }
            if c.fail_at_step == Some(state.step) && ctx.attempt() <= c.fail_attempts {
                return Err(TrainError::Injected(state.step));
            }
            // Actor first: it reads the critics from before this iteration's critic update.
            let mut actor_loss = 0.0;
            for _ in 0..c.actor_updates {
                actor_loss = run.actor_step(&mut nets, &mut state, &mut bufs)?;
            }
            let (updated, parts) = run.critic_step(nets, &mut state, &mut bufs)?;
            nets = updated;
            state.step += 1;
            if calibration::is_curve_step(state.step, c.steps) {
                let cal = nets.calibration(&run.p, &run.returns, &cal_rows, c.gamma, &run.plain)?;
                state.curve.push(cal.point(state.step));
            }
            run.report(ctx, &mut state, actor_loss, &parts);
            if state.step.is_multiple_of(c.checkpoint_every) && state.step < c.steps {
                ctx.save_checkpoint("train", state.step, nets.encode(&state)?, false)?;
            }
        }
        ctx.save_checkpoint("train", state.step, nets.encode(&state)?, true)?;
        run.outcome(&nets, &state)
    }
}

impl Run<'_> {
    fn dims(&self) -> (usize, usize, usize) {
        (self.p.obs_dim, self.p.act_dim, self.p.len())
    }

    /// Every network, initialised in a fixed order from the job's generator.
    fn build(&self, g: &mut Rng) -> Result<Nets, TrainError> {
        let (c, dev) = (self.c, &self.dev);
        let (od, ad, _) = self.dims();
        let critics = Critics::new(od, ad, c.critic_hidden, c.critic_layers, c.critic_activation, g, dev);
        let target = critics.valid();
        let actor = EpsLearner::new(
            c.train_engine,
            EpsNet::new(ad, od, &c.actor, g, dev),
            (ad, od),
            &c.actor,
            true,
        )?;
        Ok(Nets {
            critics,
            target,
            actor,
            critic_optim: AdamConfig::new().init(),
            fast: None,
        })
    }

    fn fast_critics(&self, nets: &Nets) -> Result<FastCritics, TrainError> {
        let c = self.c;
        let (od, ad, _) = self.dims();
        let shape = (od, ad, c.critic_hidden, c.critic_layers);
        let mish = c.critic_activation == Activation::Mish;
        FastCritics::new(&nets.critics.valid(), &nets.target, shape, mish).map_err(compute)
    }

    /// The networks and optimizer state of a checkpoint (with the engine it was written by).
    fn restore(&self, mut nets: Nets, blobs: &[(String, Vec<u8>)]) -> Result<Nets, TrainError> {
        let c = self.c;
        let b = |name| checkpoint::blob(blobs, name);
        nets.critics = checkpoint::load_module(nets.critics, b("critics")?)?;
        nets.target = checkpoint::load_module(nets.target, b("target")?)?;
        nets.actor.restore(blobs, "actor")?;
        let blob = b("critic_optim")?;
        match c.train_engine {
            TrainEngine::Burn => {
                nets.critic_optim = load_burn_optimizer(nets.critic_optim, blob, "`critic_optim`")?;
            }
            TrainEngine::Fast => {
                let mut f = self.fast_critics(&nets)?;
                f.adam = Adam::from_bytes(blob, f.p.len()).map_err(|e| {
                    TrainError::Checkpoint(format!(
                        "`critic_optim`: {e} (was the job started with `train_engine: \"burn\"`? resume with the engine it started with)"
                    ))
                })?;
                nets.fast = Some(f);
            }
        }
        Ok(nets)
    }

    /// One weighted update of the diffusion actor on a fresh minibatch; its loss.
    fn actor_step(&self, nets: &mut Nets, state: &mut State, bufs: &mut Buffers) -> Result<f64, TrainError> {
        let (c, p, schedule, dev, plain) = (self.c, &self.p, &self.schedule, &self.dev, &self.plain);
        let (od, ad, n) = self.dims();
        let g = &mut state.rng;
        let bs = c.actor_batch;
        let idx: Vec<usize> = (0..bs).map(|_| g.random_range(0..n)).collect();
        Prepared::gather(&p.observations, od, &idx, &mut bufs.gather);
        let s_host = bufs.gather.clone();
        let s_p = tensor2(bufs.gather.clone(), [bs, od], plain);
        Prepared::gather(&p.actions, ad, &idx, &mut bufs.gather);
        let a_host = bufs.gather.clone();
        let [v_h, q_h, q_r, v_r] = match &mut nets.fast {
            Some(f) => f.actor_values(&s_host, &a_host, bs),
            None => {
                let sa_p = Tensor::cat(vec![s_p.clone(), tensor2(a_host.clone(), [bs, ad], plain)], 1);
                let frozen = nets.critics.valid();
                [
                    host(frozen.v_h.forward(s_p.clone())),
                    host(nets.target.q_h_max(sa_p.clone())),
                    host(nets.target.q_r_min(sa_p)),
                    host(frozen.v_r.forward(s_p)),
                ]
            }
        };
        let w: Vec<f32> = (0..bs)
            .map(|i| {
                fisor_weight(
                    v_h[i],
                    q_h[i],
                    q_r[i],
                    v_r[i],
                    c.reward_temperature as f32,
                    c.cost_temperature as f32,
                    c.reward_weight_clip as f32,
                    c.cost_weight_clip as f32,
                )
            })
            .collect();
        let zeta = normal(bs * ad, g);
        let j: Vec<usize> = (0..bs).map(|_| g.random_range(0..schedule.steps())).collect();
        schedule.noise(&a_host, &zeta, &j, ad, &mut bufs.noisy);
        let t: Vec<f32> = j.iter().map(|&x| x as f32).collect();
        let masks = bufs
            .actor_masks
            .draw(c.actor.blocks, bs, c.actor.hidden, c.actor.dropout, g);
        let batch = EpsBatch {
            rows: bs,
            noisy: &bufs.noisy,
            cond: &s_host,
            t: &t,
            target: &zeta,
            weights: Some(&w),
            masks,
        };
        let k = state.actor_updates.min(c.actor_lr_decay_steps) as f64 / c.actor_lr_decay_steps.max(1) as f64;
        let lr = c.lr * 0.5 * (1.0 + (std::f64::consts::PI * k).cos());
        let actor_loss = nets.actor.step(lr, batch, dev)?;
        nets.actor.ema_update(c.actor_tau);
        state.actor_updates += 1;
        Ok(actor_loss)
    }

    /// One update of every critic on a fresh minibatch; the losses (V_r, Q_r, V_h, Q_h). Takes
    /// the networks by value: the burn engine's optimizer step consumes the modules.
    fn critic_step(
        &self,
        mut nets: Nets,
        state: &mut State,
        bufs: &mut Buffers,
    ) -> Result<(Nets, [f64; 4]), TrainError> {
        let (c, p, dev, plain) = (self.c, &self.p, &self.dev, &self.plain);
        let (od, ad, n) = self.dims();
        let idx: Vec<usize> = (0..c.critic_batch).map(|_| state.rng.random_range(0..n)).collect();
        let parts = match &mut nets.fast {
            Some(f) => {
                let [s, s2, a, r, h, mask] = &mut bufs.fast;
                Prepared::gather(&p.observations, od, &idx, s);
                Prepared::gather(&p.next_observations, od, &idx, s2);
                Prepared::gather(&p.actions, ad, &idx, a);
                Prepared::gather(&p.rewards, 1, &idx, r);
                Prepared::gather(&p.h, 1, &idx, h);
                Prepared::gather(&p.masks, 1, &idx, mask);
                let b = CriticBatch {
                    rows: idx.len(),
                    s,
                    s2,
                    a,
                    r,
                    h,
                    mask,
                };
                f.step(&b, &self.hyper)
            }
            None => {
                let (loss, parts) =
                    critic_loss(c, &nets.critics, &nets.target, p, &idx, (dev, plain), &mut bufs.gather);
                let grads = GradientsParams::from_grads(loss.backward(), &nets.critics);
                nets.critics = nets.critic_optim.step(c.lr, nets.critics, grads);
                nets.target = ema::update(nets.target, &nets.critics.valid(), c.tau);
                parts
            }
        };
        Ok((nets, parts))
    }

    fn report(&self, ctx: &mut dyn TrainContext, state: &mut State, actor_loss: f64, parts: &[f64]) {
        let c = self.c;
        if state.step.is_multiple_of(c.report_every) || state.step == c.steps {
            state.scalars = BTreeMap::from([
                ("actor_loss".to_string(), actor_loss),
                ("v_r_loss".to_string(), parts[0]),
                ("q_r_loss".to_string(), parts[1]),
                ("v_h_loss".to_string(), parts[2]),
                ("q_h_loss".to_string(), parts[3]),
            ]);
            state
                .scalars
                .extend(state.curve.last().map(CurvePoint::scalars).unwrap_or_default());
            ctx.report(&Progress {
                phase: "train".into(),
                step: state.step,
                total: c.steps,
                scalars: state.scalars.clone(),
            });
        }
    }

    /// The artifact (actor and critics, the serving block) and the job's result.
    fn outcome(&self, nets: &Nets, state: &State) -> Result<TrainOutcome, TrainError> {
        let (c, p, plain, returns) = (self.c, &self.p, &self.plain, &self.returns);
        let (od, ad, n) = self.dims();
        let actor = checkpoint::module_bytes(&nets.actor.ema_net()?.valid())?;
        let (online, target) = nets.critic_modules()?;
        let critics = checkpoint::module_bytes(&target.valid())?;
        let values = checkpoint::module_bytes(&online.valid())?;
        let feasible_on_data = feasible_on_data(&online.valid().v_h, &p.observations, od, plain);
        let all: Vec<usize> = (0..n).collect();
        let on_data = critic_values(&online.valid(), &target.valid(), p, &all, plain);
        let mut cal = calibration::calibrate(returns, &all, &on_data, "v_h", c.gamma);
        cal.curve = state.curve.clone();
        cal.warn_if_uncalibrated("fisor");
        Ok(TrainOutcome {
            artifact: Artifact {
                files: vec![
                    ("actor.bpk".into(), actor),
                    ("target_critics.bpk".into(), critics),
                    ("critics.bpk".into(), values),
                ],
                serving: serde_json::to_value(FisorServing {
                    obs_dim: od,
                    act_dim: ad,
                    actor: c.actor,
                    critic_hidden: c.critic_hidden,
                    critic_layers: c.critic_layers,
                    critic_activation: c.critic_activation,
                    diffusion_steps: c.diffusion_steps,
                    sampler_noise: c.sampler_noise,
                    candidates: c.candidates,
                    action_mid: p.action_mid.clone(),
                    action_half: p.action_half.clone(),
                    reward_scale: p.reward_scale,
                })
                .map_err(|e| TrainError::Compute(e.to_string()))?,
            },
            result: json!({"steps": state.step, "actor_updates": state.actor_updates, "final": state.scalars, "transitions": n,
                           "feasible_on_data": feasible_on_data, "critic_calibration": cal}),
        })
    }
}
