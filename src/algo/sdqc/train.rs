//! The SDQC trainer: phase 1 (diffusion behaviour cloner + K behaviour actions per state),
//! phase 2 (reward and cost stacks with Q-supervised contrastive representations), phase 3
//! (π_r, π_h, π_to by weighted diffusion regression). Checkpoints at every phase boundary and
//! every `checkpoint_every` steps hold everything, including the behaviour actions, so a resumed
//! job never regenerates them.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;
use rand::seq::index::sample;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::condition;
use super::config::{PolicyCondition, SdqcConfig};
use super::critic_losses::{StackBatch, cost_loss, reward_loss};
use super::fast_critics::{CriticBatch, FastStack, Hyper};
use super::gate::Gate;
use super::nets::{CostStack, RewardStack};
use super::on_data;
use super::phase3_values::{Phase3Values, Values};
use super::serving::SdqcServing;
use super::weights::{SampleValues, policy_weights};
use crate::algo::calibration::{self, BehaviourReturns, Calibration, CurvePoint};
use crate::algo::fisor::Prepared;
use crate::algo::nn::diffusion::{ContinuousVp, T_MAX, T_MIN, VpSchedule, dpm_solver};
use crate::algo::nn::encoder::{EncoderKind, EncoderShape};
use crate::algo::nn::fasttrain::TrainEngine;
use crate::algo::nn::fasttrain::adam::Adam;
use crate::algo::nn::fasttrain::learner::{EpsBatch, EpsLearner, HostMasks, load_burn_optimizer};
use crate::algo::nn::frozen::kernels::concat_rows;
use crate::algo::nn::resnet::EpsNet;
use crate::algo::nn::{dropout_mask, ema, host, normal, tensor2};
use crate::algo::{Artifact, Progress, Stop, TrainContext, TrainError, TrainOutcome, Trainer, checkpoint};
use crate::dataset::Dataset;
use crate::rng::{Rng, rng};

pub struct Sdqc {
    pub config: SdqcConfig,
    pub seed: u64,
}

#[derive(Serialize, Deserialize)]
struct State {
    /// 1: behaviour cloner, 2: critics, 3: policies, 4: done.
    phase: u32,
    /// Step within the phase.
    step: u64,
    /// Steps over all phases (what `fail_at_step` counts).
    global: u64,
    rng: Rng,
    scalars: BTreeMap<String, f64>,
    /// The critics' calibration curve so far (phase 2).
    #[serde(default)]
    curve: Vec<CurvePoint>,
}

fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

fn opt_bytes(o: &ModuleOptimizer) -> Result<Vec<u8>, TrainError> {
    Ok(o.into_bytes().map_err(compute)?.to_vec())
}

/// Every network and optimizer of the run.
struct Nets {
    bc: EpsLearner,
    reward: RewardStack,
    reward_t: RewardStack,
    reward_opt: ModuleOptimizer,
    cost: CostStack,
    cost_t: CostStack,
    cost_opt: ModuleOptimizer,
    pi: [EpsLearner; 3],
    /// Behaviour actions [N, K, A] (scaled to [−1, 1]); empty until phase 1 ends.
    beh: Vec<f32>,
    /// The stacks on the training fast path (reward, cost); when present they hold the
    /// current parameters and optimizer state, and the burn modules above are written from
    /// them whenever they are read (checkpoints, phase 3).
    fast: Option<(FastStack, FastStack)>,
}

const PI_NAMES: [&str; 3] = ["pi_r", "pi_h", "pi_to"];

impl Nets {
    /// The stacks as burn modules (written from the fast path when it holds them).
    fn stacks(&self) -> Result<(RewardStack, RewardStack, CostStack, CostStack), TrainError> {
        match &self.fast {
            None => Ok((
                self.reward.clone(),
                self.reward_t.clone(),
                self.cost.clone(),
                self.cost_t.clone(),
            )),
            Some((fr, fc)) => {
                let (r, rt) = fr
                    .write_reward(self.reward.clone(), self.reward_t.clone())
                    .map_err(compute)?;
                let (c, ct) = fc.write_cost(self.cost.clone(), self.cost_t.clone()).map_err(compute)?;
                Ok((r, rt, c, ct))
            }
        }
    }

    /// The current stacks' calibration on dataset rows `rows`.
    fn calibration(
        &self,
        p: &Prepared,
        returns: &BehaviourReturns,
        rows: &[usize],
        gamma: f64,
        dev: &Device,
    ) -> Result<Calibration, TrainError> {
        let (reward, _, cost, _) = self.stacks()?;
        let values = on_data::critic_values(&reward.valid(), &cost.valid(), p, rows, dev);
        Ok(calibration::calibrate(returns, rows, &values, "v_h_low", gamma))
    }

    fn encode(&self, state: &State) -> Result<Vec<u8>, TrainError> {
        let (reward, reward_t, cost, cost_t) = self.stacks()?;
        let (ro, co) = match &self.fast {
            Some((fr, fc)) => (fr.adam.to_bytes(), fc.adam.to_bytes()),
            None => (opt_bytes(&self.reward_opt)?, opt_bytes(&self.cost_opt)?),
        };
        let mut blobs: Vec<(String, Vec<u8>)> = vec![
            ("reward".into(), checkpoint::module_bytes(&reward)?),
            ("reward_t".into(), checkpoint::module_bytes(&reward_t)?),
            ("reward_opt".into(), ro),
            ("cost".into(), checkpoint::module_bytes(&cost)?),
            ("cost_t".into(), checkpoint::module_bytes(&cost_t)?),
            ("cost_opt".into(), co),
            ("beh".into(), checkpoint::f32_bytes(&self.beh)),
        ];
        blobs.extend(self.bc.blobs("bc")?);
        for (pi, name) in self.pi.iter().zip(PI_NAMES) {
            blobs.extend(pi.blobs(name)?);
        }
        let refs: Vec<(&str, &[u8])> = blobs.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
        checkpoint::encode(state, &refs)
    }

    fn restore(mut self, blobs: &[(String, Vec<u8>)]) -> Result<Self, TrainError> {
        let b = |n: &str| checkpoint::blob(blobs, n);
        self.bc.restore(blobs, "bc")?;
        self.reward = checkpoint::load_module(self.reward, b("reward")?)?;
        self.reward_t = checkpoint::load_module(self.reward_t, b("reward_t")?)?;
        if self.fast.is_none() {
            self.reward_opt = load_burn_optimizer(self.reward_opt, b("reward_opt")?, "`reward_opt`")?;
        }
        self.cost = checkpoint::load_module(self.cost, b("cost")?)?;
        self.cost_t = checkpoint::load_module(self.cost_t, b("cost_t")?)?;
        if self.fast.is_none() {
            self.cost_opt = load_burn_optimizer(self.cost_opt, b("cost_opt")?, "`cost_opt`")?;
        }
        self.beh = checkpoint::f32s(b("beh")?, "beh")?;
        for (pi, name) in self.pi.iter_mut().zip(PI_NAMES) {
            pi.restore(blobs, name)?;
        }
        if let Some((fr, fc)) = &mut self.fast {
            let (dims, nr, nc) = (fr.dims(), fr.p.len(), fc.p.len());
            let adam = |n: &str, len: usize| {
                Adam::from_bytes(b(n)?, len).map_err(|e| TrainError::Checkpoint(format!("`{n}`: {e}")))
            };
            let (ra, ca) = (adam("reward_opt", nr)?, adam("cost_opt", nc)?);
            *fr = FastStack::reward(&self.reward, &self.reward_t, dims).map_err(compute)?;
            *fc = FastStack::cost(&self.cost, &self.cost_t, dims).map_err(compute)?;
            fr.adam = ra;
            fc.adam = ca;
        }
        Ok(self)
    }
}

/// Attention-dropout mask for a batch (ATN encoder in training).
fn attn_mask(shape: &EncoderShape, rows: usize, obs_dim: usize, g: &mut Rng, dev: &Device) -> Option<Tensor<4>> {
    if shape.kind != EncoderKind::Atn || shape.dropout <= 0.0 {
        return None;
    }
    let n = rows * shape.heads * obs_dim * obs_dim;
    Some(Tensor::from_data(
        TensorData::new(dropout_mask(n, shape.dropout, g), [rows, shape.heads, obs_dim, obs_dim]),
        dev,
    ))
}

struct Batch {
    s: Tensor<2>,
    /// Plain-device copies for no-grad forwards (frozen and target networks live there, so no
    /// autodiff graph is ever built for them).
    s_p: Tensor<2>,
    s2_p: Tensor<2>,
    a_p: Tensor<2>,
    a: Tensor<2>,
    r: Tensor<2>,
    h: Tensor<2>,
    mask: Tensor<2>,
    beh: Vec<f32>,
}

fn batch(p: &Prepared, beh: &[f32], k: usize, idx: &[usize], dev: &Device, plain: &Device) -> Batch {
    let (b, od, ad) = (idx.len(), p.obs_dim, p.act_dim);
    let mut buf = Vec::new();
    Prepared::gather(&p.observations, od, idx, &mut buf);
    let s = tensor2(buf.clone(), [b, od], dev);
    let s_p = tensor2(buf.clone(), [b, od], plain);
    Prepared::gather(&p.next_observations, od, idx, &mut buf);
    let s2_p = tensor2(buf.clone(), [b, od], plain);
    Prepared::gather(&p.actions, ad, idx, &mut buf);
    let a_host = buf.clone();
    let a_p = tensor2(a_host.clone(), [b, ad], plain);
    let col = |v: &[f32]| tensor2(idx.iter().map(|&i| v[i]).collect(), [b, 1], dev);
    let mut bb = Vec::new();
    if !beh.is_empty() {
        Prepared::gather(beh, k * ad, idx, &mut bb);
    }
    Batch {
        s,
        s_p,
        s2_p,
        a_p,
        a: tensor2(a_host.clone(), [b, ad], dev),
        r: col(&p.rewards),
        h: col(&p.h),
        mask: col(&p.masks),
        beh: bb,
    }
}

impl Sdqc {
    fn stop_or_fail(&self, ctx: &mut dyn TrainContext, nets: &Nets, state: &State) -> Result<(), TrainError> {
        if let Some(stop) = ctx.stop_requested() {
            if stop == Stop::Shutdown {
                ctx.save_checkpoint(phase_name(state.phase), state.global, nets.encode(state)?, false)?;
            }
            return Err(TrainError::Stopped(stop));
        }
        if self.config.fail_at_step == Some(state.global) && ctx.attempt() <= self.config.fail_attempts {
            return Err(TrainError::Injected(state.global));
        }
        Ok(())
    }

    fn after_step(
        &self,
        ctx: &mut dyn TrainContext,
        nets: &Nets,
        state: &mut State,
        total: u64,
        scalars: &[(&str, f64)],
    ) -> Result<(), TrainError> {
        let c = &self.config;
        state.step += 1;
        state.global += 1;
        if state.step.is_multiple_of(c.report_every) || state.step == total {
            state.scalars = scalars.iter().map(|(k, v)| (k.to_string(), *v)).collect();
            ctx.report(&Progress {
                phase: phase_name(state.phase).into(),
                step: state.step,
                total,
                scalars: state.scalars.clone(),
            });
        }
        if state.step.is_multiple_of(c.checkpoint_every) && state.step < total {
            ctx.save_checkpoint(phase_name(state.phase), state.global, nets.encode(state)?, false)?;
        }
        Ok(())
    }
}

/// One phase-3 policy's update: its learner and the draws of its minibatch.
struct PolicyUpdate<'a> {
    pi: &'a mut EpsLearner,
    zeta: Vec<f32>,
    noisy: Vec<f32>,
    t: Vec<f32>,
    masks: Option<&'a [Vec<f32>]>,
    cond: &'a [f32],
    w: &'a [f32],
}

impl PolicyUpdate<'_> {
    fn run(self, lr: f64, tau: f64, dev: &Device) -> Result<f64, TrainError> {
        let batch = EpsBatch {
            rows: self.w.len(),
            noisy: &self.noisy,
            cond: self.cond,
            t: &self.t,
            target: &self.zeta,
            weights: Some(self.w),
            masks: self.masks,
        };
        let l = self.pi.step(lr, batch, dev)?;
        self.pi.ema_update(tau);
        Ok(l)
    }
}

fn phase_name(p: u32) -> &'static str {
    match p {
        1 => "behaviour",
        2 => "critics",
        3 => "policies",
        _ => "done",
    }
}

impl Trainer for Sdqc {
    fn run(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        let c = &self.config;
        let p = Prepared::new(d, "sdqc", c.cost_scale as f32, c.normalize_rewards)?;
        let plain = ctx.device();
        let run = Run {
            sdqc: self,
            dev: plain.clone().autodiff(),
            plain,
            enc: c.phase2.encoder.shape(p.obs_dim),
            vp: ContinuousVp::default(),
            sched: VpSchedule::new(c.diffusion_steps),
            returns: BehaviourReturns::new(d, &p.h, &p.rewards, &p.masks, c.gamma),
            p,
        };
        let mut g = rng(self.seed);
        let mut nets = run.build(&mut g)?;
        let mut state = State {
            phase: 1,
            step: 0,
            global: 0,
            rng: g,
            scalars: BTreeMap::new(),
            curve: Vec::new(),
        };
        if let Some(bytes) = ctx.load_checkpoint()? {
            let (s, blobs): (State, _) = checkpoint::decode(&bytes)?;
            nets = nets.restore(&blobs)?;
            state = s;
        }
        let mut bufs = Buffers::default();
        run.behaviour_cloner(ctx, &mut nets, &mut state, &mut bufs)?;
        run.behaviour_actions(ctx, &mut nets, &mut state)?;
        let mut nets = run.critics(ctx, nets, &mut state, &mut bufs)?;
        let fitted = run.policies(ctx, &mut nets, &mut state, &mut bufs)?;
        state.phase = 4;
        ctx.save_checkpoint("policies", state.global, nets.encode(&state)?, true)?;
        run.outcome(&nets, &state, fitted)
    }
}

/// One training run's fixed inputs, shared by its phase functions.
struct Run<'a> {
    sdqc: &'a Sdqc,
    p: Prepared,
    /// The plain compute device (no-grad forwards) and its autodiff twin (training).
    plain: Device,
    dev: Device,
    enc: EncoderShape,
    vp: ContinuousVp,
    sched: VpSchedule,
    /// The behaviour's Monte-Carlo returns (the critics' calibration).
    returns: BehaviourReturns,
}

/// Minibatch buffers reused from step to step.
#[derive(Default)]
struct Buffers {
    s: Vec<f32>,
    a: Vec<f32>,
    s2: Vec<f32>,
    beh: Vec<f32>,
}

/// Phase 3's inputs, computed once for the whole dataset.
struct FrozenInputs {
    table: Values,
    /// The observations as the policies that read them see them.
    cond_obs: Vec<f32>,
    norms: Option<[condition::Affine; 3]>,
    policy_inputs: serde_json::Value,
}

/// What phase 3 hands to the artifact: the conditioning maps folded into the exported
/// policies (when standardized) and the result's `policy_inputs` / `policy_weights`.
struct Phase3Summary {
    norms: Option<[condition::Affine; 3]>,
    policy_inputs: serde_json::Value,
    policy_weights: serde_json::Value,
}

impl Run<'_> {
    fn c(&self) -> &SdqcConfig {
        &self.sdqc.config
    }

    fn dims(&self) -> (usize, usize, usize) {
        (self.p.obs_dim, self.p.act_dim, self.p.len())
    }

    /// Every network, initialised in a fixed order from the job's generator.
    fn build(&self, g: &mut Rng) -> Result<Nets, TrainError> {
        let (c, enc, dev) = (self.c(), &self.enc, &self.dev);
        let (od, ad, _) = self.dims();
        let eng = c.train_engine;
        let bc = EpsLearner::new(
            eng,
            EpsNet::new(ad, od, &c.phase1.net, g, dev),
            (ad, od),
            &c.phase1.net,
            false,
        )?;
        let reward = RewardStack::new(od, ad, enc, c.phase2.critic_hidden, g, dev);
        let cost = CostStack::new(od, ad, enc, c.phase2.critic_hidden, g, dev);
        let pi_nets = c
            .phase3
            .condition
            .dims(od, enc.z_dim)
            .map(|cd| (cd, EpsNet::new(ad, cd, &c.phase3.net, g, dev)));
        let adam = || AdamConfig::new().init();
        let [p0, p1, p2] = pi_nets.map(|(cd, net)| EpsLearner::new(eng, net, (ad, cd), &c.phase3.net, true));
        let mut nets = Nets {
            bc,
            reward_t: reward.valid(),
            reward,
            reward_opt: adam(),
            cost_t: cost.valid(),
            cost,
            cost_opt: adam(),
            pi: [p0?, p1?, p2?],
            beh: Vec::new(),
            fast: None,
        };
        if eng == TrainEngine::Fast && enc.kind == EncoderKind::Mlp {
            let dims = (od, ad, enc.hidden, enc.z_dim, c.phase2.critic_hidden);
            nets.fast = Some((
                FastStack::reward(&nets.reward, &nets.reward_t, dims).map_err(compute)?,
                FastStack::cost(&nets.cost, &nets.cost_t, dims).map_err(compute)?,
            ));
        }
        Ok(nets)
    }

    /// Phase 1a: the behaviour cloner (continuous-time ε-prediction).
    fn behaviour_cloner(
        &self,
        ctx: &mut dyn TrainContext,
        nets: &mut Nets,
        state: &mut State,
        bufs: &mut Buffers,
    ) -> Result<(), TrainError> {
        let (c, p, vp, dev) = (self.c(), &self.p, &self.vp, &self.dev);
        let (od, ad, n) = self.dims();
        let mut bc_masks = HostMasks::default();
        while state.phase == 1 && state.step < c.phase1.steps {
            self.sdqc.stop_or_fail(ctx, nets, state)?;
            let g = &mut state.rng;
            let bs = c.phase1.batch;
            let idx: Vec<usize> = (0..bs).map(|_| g.random_range(0..n)).collect();
            Prepared::gather(&p.observations, od, &idx, &mut bufs.s);
            Prepared::gather(&p.actions, ad, &idx, &mut bufs.a);
            let ts: Vec<f64> = (0..bs).map(|_| g.random_range(T_MIN..T_MAX)).collect();
            let zeta = normal(bs * ad, g);
            let noisy: Vec<f32> = (0..bs * ad)
                .map(|i| {
                    (vp.alpha(ts[i / ad]) * f64::from(bufs.a[i]) + vp.sigma(ts[i / ad]) * f64::from(zeta[i])) as f32
                })
                .collect();
            let t: Vec<f32> = ts.iter().map(|v| *v as f32).collect();
            let n1 = &c.phase1.net;
            let masks = bc_masks.draw(n1.blocks, bs, n1.hidden, n1.dropout, g);
            let batch = EpsBatch {
                rows: bs,
                noisy: &noisy,
                cond: &bufs.s,
                t: &t,
                target: &zeta,
                weights: None,
                masks,
            };
            let l = nets.bc.step(c.phase1.lr, batch, dev)?;
            self.sdqc
                .after_step(ctx, nets, state, c.phase1.steps, &[("bc_loss", l)])?;
        }
        Ok(())
    }

    /// Phase 1b: K in-support actions per dataset state with DPM-Solver, in chunks; the
    /// checkpoint at its end holds them.
    fn behaviour_actions(
        &self,
        ctx: &mut dyn TrainContext,
        nets: &mut Nets,
        state: &mut State,
    ) -> Result<(), TrainError> {
        let (c, p, vp, plain) = (self.c(), &self.p, &self.vp, &self.plain);
        let (od, ad, n) = self.dims();
        let (eng, k) = (c.train_engine, c.phase1.behaviour_actions);
        if state.phase == 1 {
            // The burn engine samples with the module; the fast one on its flat parameters.
            let bc_burn = match eng {
                TrainEngine::Burn => Some(nets.bc.net()?.valid()),
                TrainEngine::Fast => None,
            };
            let mut beh = Vec::with_capacity(n * k * ad);
            let chunk = c.phase1.chunk;
            let mut start = 0;
            while start < n {
                self.sdqc.stop_or_fail(ctx, nets, state)?;
                let end = (start + chunk).min(n);
                let rows = (end - start) * k;
                let mut s_rep: Vec<f32> = Vec::with_capacity(rows * od);
                for i in start..end {
                    for _ in 0..k {
                        s_rep.extend_from_slice(&p.observations[i * od..(i + 1) * od]);
                    }
                }
                let mut x = normal(rows * ad, &mut state.rng);
                if let Some(bc) = &bc_burn {
                    let s = tensor2(s_rep, [rows, od], plain);
                    dpm_solver(vp, &mut x, c.phase1.solver_steps, |xs, t| {
                        host(bc.forward(
                            tensor2(xs.to_vec(), [rows, ad], plain),
                            s.clone(),
                            tensor2(vec![t as f32; rows], [rows, 1], plain),
                            &None,
                        ))
                    });
                } else {
                    let learner = &mut nets.bc;
                    dpm_solver(vp, &mut x, c.phase1.solver_steps, |xs, t| {
                        let tv = vec![t as f32; rows];
                        learner
                            .eval_host(xs, &s_rep, &tv, rows)
                            .map(<[f32]>::to_vec)
                            .unwrap_or_default()
                    });
                }
                beh.extend(x);
                start = end;
                ctx.report(&Progress {
                    phase: "behaviour-actions".into(),
                    step: end as u64,
                    total: n as u64,
                    scalars: BTreeMap::new(),
                });
            }
            nets.beh = beh;
            state.phase = 2;
            state.step = 0;
            ctx.save_checkpoint("behaviour", state.global, nets.encode(state)?, false)?;
        }

        Ok(())
    }

    fn critic_hyper(&self) -> Hyper {
        let (c, p2) = (self.c(), &self.c().phase2);
        Hyper {
            gamma: c.gamma,
            expectile: c.expectile,
            k: c.phase1.behaviour_actions,
            subset: p2.subset,
            eta: p2.eta,
            nu: p2.nu,
            delta: p2.delta,
            lr: p2.lr,
            tau: c.tau,
            cost_ensemble: p2.cost_ensemble,
        }
    }

    /// Phase 2: both stacks, one step each per iteration; the calibration curve on the way.
    /// Takes the networks by value: the burn engine's optimizer step consumes the modules.
    fn critics(
        &self,
        ctx: &mut dyn TrainContext,
        mut nets: Nets,
        state: &mut State,
        bufs: &mut Buffers,
    ) -> Result<Nets, TrainError> {
        let (c, p, enc, dev, plain) = (self.c(), &self.p, &self.enc, &self.dev, &self.plain);
        let (od, ad, n) = self.dims();
        let k = c.phase1.behaviour_actions;
        let returns = &self.returns;
        let p2 = &c.phase2;
        let gamma = c.gamma;
        let cal_rows = calibration::curve_rows(n);
        let hp = self.critic_hyper();
        while state.phase == 2 && state.step < p2.steps {
            self.sdqc.stop_or_fail(ctx, &nets, state)?;
            let g = &mut state.rng;
            let bs = p2.batch;
            let idx: Vec<usize> = (0..bs).map(|_| g.random_range(0..n)).collect();
            let anchors: Vec<usize> = sample(g, p2.subset, p2.anchors).into_vec();
            let (pr, pc): ([f64; 3], [f64; 4]) = if let Some((fr, fc)) = &mut nets.fast {
                let (s_h, s2_h, a_h) = (&mut bufs.s, &mut bufs.s2, &mut bufs.a);
                Prepared::gather(&p.observations, od, &idx, s_h);
                Prepared::gather(&p.next_observations, od, &idx, s2_h);
                Prepared::gather(&p.actions, ad, &idx, a_h);
                Prepared::gather(&nets.beh, k * ad, &idx, &mut bufs.beh);
                let col = |v: &[f32]| idx.iter().map(|&i| v[i]).collect::<Vec<f32>>();
                let (r, h, mask) = (col(&p.rewards), col(&p.h), col(&p.masks));
                let cb = CriticBatch {
                    rows: bs,
                    s: s_h,
                    s2: s2_h,
                    a: a_h,
                    signal: &r,
                    mask: &mask,
                    beh: &bufs.beh,
                    anchors: &anchors,
                };
                // The stacks share nothing but the batch: one update each, concurrently.
                let cc = CriticBatch { signal: &h, ..cb };
                let (pr, pc) = rayon::join(|| fr.step(&cb, &hp), || fc.step(&cc, &hp));
                ([pr[0], pr[1], pr[2]], [pc[0], pc[1], pc[2], pc[3]])
            } else {
                let b = batch(p, &nets.beh, k, &idx, dev, plain);
                let (attn_r, attn_c) = (attn_mask(enc, bs, od, g, dev), attn_mask(enc, bs, od, g, dev));
                let sb = |signal: &Tensor<2>, attn| StackBatch {
                    s: b.s.clone(),
                    a: b.a.clone(),
                    s_p: b.s_p.clone(),
                    s2_p: b.s2_p.clone(),
                    a_p: b.a_p.clone(),
                    signal: signal.clone(),
                    mask: b.mask.clone(),
                    beh: &b.beh,
                    anchors: &anchors,
                    attn,
                };
                let (loss, pr) = reward_loss(&nets.reward, &nets.reward_t, sb(&b.r, attn_r), &hp, dev, plain);
                let grads = GradientsParams::from_grads(loss.backward(), &nets.reward);
                nets.reward = nets.reward_opt.step(p2.lr, nets.reward, grads);
                nets.reward_t = ema::update(nets.reward_t, &nets.reward.valid(), c.tau);
                let (loss, pc) = cost_loss(&nets.cost, &nets.cost_t, sb(&b.h, attn_c), &hp, dev, plain);
                let grads = GradientsParams::from_grads(loss.backward(), &nets.cost);
                nets.cost = nets.cost_opt.step(p2.lr, nets.cost, grads);
                nets.cost_t = ema::update(nets.cost_t, &nets.cost.valid(), c.tau);
                (pr, pc)
            };
            if calibration::is_curve_step(state.step + 1, p2.steps) {
                let point = nets
                    .calibration(p, returns, &cal_rows, gamma, plain)?
                    .point(state.step + 1);
                state.curve.push(point);
            }
            let mut sc = vec![
                ("v_r_loss", pr[0]),
                ("q_r_loss", pr[1]),
                ("contrastive_r", pr[2]),
                ("v_low_loss", pc[0]),
                ("v_up_loss", pc[1]),
                ("q_h_loss", pc[2]),
                ("contrastive_h", pc[3]),
            ];
            let latest = state.curve.last().map(CurvePoint::scalars).unwrap_or_default();
            sc.extend(latest.iter().map(|(k, v)| (k.as_str(), *v)));
            self.sdqc.after_step(ctx, &nets, state, p2.steps, &sc)?;
        }
        // From here on the stacks are read through the burn modules.
        let (r, rt, cs, ct) = nets.stacks()?;
        (nets.reward, nets.reward_t, nets.cost, nets.cost_t) = (r, rt, cs, ct);
        if state.phase == 2 {
            state.phase = 3;
            state.step = 0;
            ctx.save_checkpoint("critics", state.global, nets.encode(state)?, false)?;
        }

        Ok(nets)
    }

    /// The frozen phase-2 values of every dataset state and the policies' conditioning
    /// (standardized when configured): what phase 3 gathers its minibatches from.
    fn frozen_inputs(&self, nets: &Nets) -> FrozenInputs {
        let (c, p, plain) = (self.c(), &self.p, &self.plain);
        let (od, _, n) = self.dims();
        let p3 = &c.phase3;
        // The phase-2 networks are frozen now: plain-device copies for no-grad forwards.
        let values = Phase3Values::new(
            c.train_engine == TrainEngine::Fast,
            (&nets.reward, &nets.cost),
            (&nets.reward_t, &nets.cost_t),
            plain,
        );
        let mut table = values.eval_all(&p.observations, &p.actions, n);
        // Conditioning standardized for training, folded back into the exported networks.
        let fitted = condition::fit(p3.condition, &table.zr, &table.zh, self.enc.z_dim, &p.observations, od);
        let policy_inputs = condition::summary(&fitted, p3.standardize_condition);
        let norms = p3.standardize_condition.then_some(fitted);
        let mut cond_obs = p.observations.clone();
        if let Some([r, h, _]) = &norms {
            r.apply(&mut table.zr);
            h.apply(&mut table.zh);
            // π_r's map is the observation's wherever π_r reads the observation.
            if p3.condition != PolicyCondition::Representations {
                r.apply(&mut cond_obs);
            }
        }
        FrozenInputs {
            table,
            cond_obs,
            norms,
            policy_inputs,
        }
    }

    /// Phase 3: the three weighted diffusion policies on the frozen phase-2 networks.
    fn policies(
        &self,
        ctx: &mut dyn TrainContext,
        nets: &mut Nets,
        state: &mut State,
        bufs: &mut Buffers,
    ) -> Result<Phase3Summary, TrainError> {
        let (c, p, sched, dev) = (self.c(), &self.p, &self.sched, &self.dev);
        let (od, ad, n) = self.dims();
        let (eng, zd) = (c.train_engine, self.enc.z_dim);
        let p3 = &c.phase3;
        let FrozenInputs {
            table,
            cond_obs,
            norms,
            policy_inputs,
        } = self.frozen_inputs(nets);
        let sample_values = |i: usize| SampleValues {
            q_r: table.q_r[i],
            v_r: table.v_r[i],
            q_h: table.q_h[i],
            v_low: table.v_low[i],
        };
        let [wr, wh, wto] = super::weights::spread((0..n).map(sample_values), p3);
        let policy_weights_summary = json!({"pi_r": wr, "pi_h": wh, "pi_to": wto});
        let mut pi_masks: [HostMasks; 3] = Default::default();
        while state.phase == 3 && state.step < p3.steps {
            self.sdqc.stop_or_fail(ctx, nets, state)?;
            let g = &mut state.rng;
            let bs = p3.batch;
            let idx: Vec<usize> = (0..bs).map(|_| g.random_range(0..n)).collect();
            Prepared::gather(&cond_obs, od, &idx, &mut bufs.s);
            Prepared::gather(&p.actions, ad, &idx, &mut bufs.a);
            let Values { zr, zh, .. } = table.gather(&idx);
            let mut w = [Vec::with_capacity(bs), Vec::with_capacity(bs), Vec::with_capacity(bs)];
            for &i in &idx {
                for (col, wi) in w.iter_mut().zip(policy_weights(sample_values(i), p3)) {
                    col.push(wi);
                }
            }
            let mut both = Vec::new();
            let conds: [&[f32]; 3] = match p3.condition {
                PolicyCondition::Representations => {
                    concat_rows(&zr, zd, &zh, zd, bs, &mut both);
                    [&zr, &zh, &both]
                }
                PolicyCondition::State => [&bufs.s; 3],
                PolicyCondition::StateForReward => {
                    concat_rows(&bufs.s, od, &zh, zd, bs, &mut both);
                    [&bufs.s, &zh, &both]
                }
            };
            let kk = state.step.min(p3.lr_decay_steps) as f64 / p3.lr_decay_steps.max(1) as f64;
            let lr = p3.lr * 0.5 * (1.0 + (std::f64::consts::PI * kk).cos());
            // Every draw first, in the order of one policy after another; then the three
            // updates, which share nothing but the batch, run concurrently.
            let mut draws = Vec::with_capacity(3);
            for masks in &mut pi_masks {
                let zeta = normal(bs * ad, g);
                let j: Vec<usize> = (0..bs).map(|_| g.random_range(0..sched.steps())).collect();
                let mut noisy = Vec::new();
                sched.noise(&bufs.a, &zeta, &j, ad, &mut noisy);
                let t: Vec<f32> = j.iter().map(|&x| x as f32).collect();
                let m = masks.draw(p3.net.blocks, bs, p3.net.hidden, p3.net.dropout, g);
                draws.push((zeta, noisy, t, m));
            }
            let updates: Vec<PolicyUpdate<'_>> = nets
                .pi
                .iter_mut()
                .zip(draws)
                .zip(conds)
                .zip(&w)
                .map(|(((pi, (zeta, noisy, t, masks)), cond), w)| PolicyUpdate {
                    pi,
                    zeta,
                    noisy,
                    t,
                    masks,
                    cond,
                    w,
                })
                .collect();
            let run = |u: PolicyUpdate<'_>| u.run(lr, p3.actor_tau, dev);
            let losses: Vec<f64> = if eng == TrainEngine::Fast {
                updates.into_par_iter().map(run).collect::<Result<_, _>>()?
            } else {
                updates.into_iter().map(run).collect::<Result<_, _>>()?
            };
            let sc = [
                ("pi_r_loss", losses[0]),
                ("pi_h_loss", losses[1]),
                ("pi_to_loss", losses[2]),
            ];
            self.sdqc.after_step(ctx, nets, state, p3.steps, &sc)?;
        }
        Ok(Phase3Summary {
            norms,
            policy_inputs,
            policy_weights: policy_weights_summary,
        })
    }

    /// The artifact (networks and serving block) and the job's result.
    fn outcome(&self, nets: &Nets, state: &State, fitted: Phase3Summary) -> Result<TrainOutcome, TrainError> {
        let (c, p, enc, plain, returns) = (self.c(), &self.p, self.enc, &self.plain, &self.returns);
        let (od, ad, n) = self.dims();
        let (gamma, k) = (c.gamma, c.phase1.behaviour_actions);
        let Phase3Summary {
            norms,
            policy_inputs,
            policy_weights: policy_weights_summary,
        } = fitted;
        let mut files = vec![
            (
                "reward.bpk".to_string(),
                checkpoint::module_bytes(&nets.reward.valid())?,
            ),
            (
                "reward_target.bpk".to_string(),
                checkpoint::module_bytes(&nets.reward_t.valid())?,
            ),
            ("cost.bpk".to_string(), checkpoint::module_bytes(&nets.cost.valid())?),
            (
                "cost_target.bpk".to_string(),
                checkpoint::module_bytes(&nets.cost_t.valid())?,
            ),
        ];
        for (i, (name, pi)) in PI_NAMES.iter().zip(&nets.pi).enumerate() {
            let mut net = pi.ema_net()?.valid();
            if let Some(m) = &norms {
                net = net.fold_condition(ad, &m[i].shift, &m[i].scale);
            }
            files.push((format!("{name}.bpk"), checkpoint::module_bytes(&net)?));
        }
        let (reward_v, cost_v) = (nets.reward.valid(), nets.cost.valid());
        let (gate_on_data, probe) = on_data::summarize(&reward_v, &cost_v, &p.observations, od, &p.actions, ad, plain);
        let all: Vec<usize> = (0..n).collect();
        let values = on_data::critic_values(&reward_v, &cost_v, p, &all, plain);
        let mut cal = calibration::calibrate(returns, &all, &values, "v_h_low", gamma);
        cal.curve = state.curve.clone();
        cal.warn_if_uncalibrated("sdqc");
        Ok(TrainOutcome {
            artifact: Artifact {
                files,
                serving: serde_json::to_value(SdqcServing {
                    obs_dim: od,
                    act_dim: ad,
                    encoder: enc,
                    critic_hidden: c.phase2.critic_hidden,
                    policy_net: c.phase3.net,
                    policy_condition: c.phase3.condition,
                    diffusion_steps: c.diffusion_steps,
                    sampler_noise: c.sampler_noise,
                    candidates: c.candidates,
                    safe_choice: c.safe_choice,
                    action_mid: p.action_mid.clone(),
                    action_half: p.action_half.clone(),
                    reward_scale: p.reward_scale,
                    gate: Gate::All,
                })
                .map_err(compute)?,
            },
            result: json!({"steps": state.global, "final": state.scalars, "transitions": n, "behaviour_actions": k,
                           "gate_on_data": gate_on_data, "representation_probe": probe, "critic_calibration": cal,
                           "policy_inputs": policy_inputs, "policy_weights": policy_weights_summary}),
        })
    }
}
