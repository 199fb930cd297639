//! The SDQC trainer: phase 1 (diffusion behaviour cloner + K behaviour actions per state),
//! phase 2 (reward and cost stacks with Q-supervised contrastive representations), phase 3
//! (π_r, π_h, π_to by weighted diffusion regression). Checkpoints at every phase boundary and
//! every `checkpoint_every` steps hold everything, including the behaviour actions, so a resumed
//! job never regenerates them.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use rand::RngExt;
use rand::seq::index::sample;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::config::SdqcConfig;
use super::contrastive::{contrastive_loss, neighbourhood};
use super::nets::{CostStack, RewardStack};
use crate::algo::fisor::Prepared;
use crate::algo::iql::{clipped_exp, expectile_loss, safe_expectile_loss};
use crate::algo::nn::diffusion::{ContinuousVp, T_MAX, T_MIN, VpSchedule, dpm_solver};
use crate::algo::nn::encoder::{EncoderKind, EncoderShape};
use crate::algo::nn::resnet::{EpsNet, masks};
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
}

fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

fn opt_bytes(o: &ModuleOptimizer) -> Result<Vec<u8>, TrainError> {
    Ok(o.into_bytes().map_err(compute)?.to_vec())
}

fn opt_load(o: ModuleOptimizer, blob: &[u8]) -> Result<ModuleOptimizer, TrainError> {
    o.from_bytes(Bytes::from_bytes_vec(blob.to_vec())).map_err(compute)
}

/// Every network and optimizer of the run.
struct Nets {
    bc: EpsNet,
    bc_opt: ModuleOptimizer,
    reward: RewardStack,
    reward_t: RewardStack,
    reward_opt: ModuleOptimizer,
    cost: CostStack,
    cost_t: CostStack,
    cost_opt: ModuleOptimizer,
    pi: [EpsNet; 3],
    pi_ema: [EpsNet; 3],
    pi_opt: [ModuleOptimizer; 3],
    /// Behaviour actions [N, K, A] (scaled to [−1, 1]); empty until phase 1 ends.
    beh: Vec<f32>,
}

const PI_NAMES: [&str; 3] = ["pi_r", "pi_h", "pi_to"];

impl Nets {
    fn encode(&self, state: &State) -> Result<Vec<u8>, TrainError> {
        let mut blobs: Vec<(String, Vec<u8>)> = vec![
            ("bc".into(), checkpoint::module_bytes(&self.bc)?),
            ("bc_opt".into(), opt_bytes(&self.bc_opt)?),
            ("reward".into(), checkpoint::module_bytes(&self.reward)?),
            ("reward_t".into(), checkpoint::module_bytes(&self.reward_t)?),
            ("reward_opt".into(), opt_bytes(&self.reward_opt)?),
            ("cost".into(), checkpoint::module_bytes(&self.cost)?),
            ("cost_t".into(), checkpoint::module_bytes(&self.cost_t)?),
            ("cost_opt".into(), opt_bytes(&self.cost_opt)?),
            ("beh".into(), self.beh.iter().flat_map(|v| v.to_le_bytes()).collect()),
        ];
        for (i, name) in PI_NAMES.iter().enumerate() {
            blobs.push((name.to_string(), checkpoint::module_bytes(&self.pi[i])?));
            blobs.push((format!("{name}_ema"), checkpoint::module_bytes(&self.pi_ema[i])?));
            blobs.push((format!("{name}_opt"), opt_bytes(&self.pi_opt[i])?));
        }
        let refs: Vec<(&str, &[u8])> = blobs.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
        checkpoint::encode(state, &refs)
    }

    fn restore(mut self, blobs: &[(String, Vec<u8>)]) -> Result<Self, TrainError> {
        let b = |n: &str| checkpoint::blob(blobs, n);
        self.bc = checkpoint::load_module(self.bc, b("bc")?)?;
        self.bc_opt = opt_load(self.bc_opt, b("bc_opt")?)?;
        self.reward = checkpoint::load_module(self.reward, b("reward")?)?;
        self.reward_t = checkpoint::load_module(self.reward_t, b("reward_t")?)?;
        self.reward_opt = opt_load(self.reward_opt, b("reward_opt")?)?;
        self.cost = checkpoint::load_module(self.cost, b("cost")?)?;
        self.cost_t = checkpoint::load_module(self.cost_t, b("cost_t")?)?;
        self.cost_opt = opt_load(self.cost_opt, b("cost_opt")?)?;
        self.beh = b("beh")?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let [p0, p1, p2] = self.pi;
        let [e0, e1, e2] = self.pi_ema;
        let [o0, o1, o2] = self.pi_opt;
        self.pi = [
            checkpoint::load_module(p0, b("pi_r")?)?,
            checkpoint::load_module(p1, b("pi_h")?)?,
            checkpoint::load_module(p2, b("pi_to")?)?,
        ];
        self.pi_ema = [
            checkpoint::load_module(e0, b("pi_r_ema")?)?,
            checkpoint::load_module(e1, b("pi_h_ema")?)?,
            checkpoint::load_module(e2, b("pi_to_ema")?)?,
        ];
        self.pi_opt = [
            opt_load(o0, b("pi_r_opt")?)?,
            opt_load(o1, b("pi_h_opt")?)?,
            opt_load(o2, b("pi_to_opt")?)?,
        ];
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
    a_host: Vec<f32>,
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
        a_host,
        r: col(&p.rewards),
        h: col(&p.h),
        mask: col(&p.masks),
        beh: bb,
    }
}

/// The Q grid input for the contrastive distances: rows (i, k, j) = [z̄_j, a_{anchor i, k}].
fn q_grid_input(zbar: &[f32], beh: &[f32], anchors: &[usize], m: usize, k: usize, zd: usize, ad: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(anchors.len() * k * m * (zd + ad));
    for &i in anchors {
        for kk in 0..k {
            let act = &beh[(i * k + kk) * ad..(i * k + kk + 1) * ad];
            for j in 0..m {
                out.extend_from_slice(&zbar[j * zd..(j + 1) * zd]);
                out.extend_from_slice(act);
            }
        }
    }
    out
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

fn phase_name(p: u32) -> &'static str {
    match p {
        1 => "behaviour",
        2 => "critics",
        3 => "policies",
        _ => "done",
    }
}

/// Brings a no-grad result from the plain device onto the autodiff device as a constant.
fn to_ad(t: Tensor<2>, dev: &Device) -> Tensor<2> {
    Tensor::from_data(t.into_data(), dev)
}

fn scalar(t: Tensor<1>) -> f64 {
    f64::from(t.into_scalar::<f32>())
}

impl Trainer for Sdqc {
    fn run(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        let c = &self.config;
        let p = Prepared::new(d, c.cost_scale as f32, c.normalize_rewards)
            .map_err(|e| TrainError::Config(e.replace("fisor", "sdqc")))?;
        let plain = ctx.device();
        let dev = plain.clone().autodiff();
        let (od, ad, n) = (p.obs_dim, p.act_dim, p.len());
        let (enc, zd, k) = (c.phase2.encoder, c.phase2.encoder.z_dim, c.phase1.behaviour_actions);
        let mut g = rng(self.seed);
        let bc = EpsNet::new(ad, od, &c.phase1.net, &mut g, &dev);
        let reward = RewardStack::new(od, ad, &enc, c.phase2.critic_hidden, &mut g, &dev);
        let cost = CostStack::new(od, ad, &enc, c.phase2.critic_hidden, &mut g, &dev);
        let pi = [zd, zd, 2 * zd].map(|cd| EpsNet::new(ad, cd, &c.phase3.net, &mut g, &dev));
        let adam = || AdamConfig::new().init();
        let mut nets = Nets {
            bc,
            bc_opt: adam(),
            reward_t: reward.valid(),
            reward,
            reward_opt: adam(),
            cost_t: cost.valid(),
            cost,
            cost_opt: adam(),
            pi_ema: pi.clone(),
            pi,
            pi_opt: [adam(), adam(), adam()],
            beh: Vec::new(),
        };
        let mut state = State {
            phase: 1,
            step: 0,
            global: 0,
            rng: g,
            scalars: BTreeMap::new(),
        };
        if let Some(bytes) = ctx.load_checkpoint()? {
            let (s, blobs): (State, _) = checkpoint::decode(&bytes)?;
            nets = nets.restore(&blobs)?;
            state = s;
        }
        let vp = ContinuousVp::default();
        let sched = VpSchedule::new(c.diffusion_steps);

        // Phase 1a: the behaviour cloner (continuous-time ε-prediction).
        while state.phase == 1 && state.step < c.phase1.steps {
            self.stop_or_fail(ctx, &nets, &state)?;
            let g = &mut state.rng;
            let bs = c.phase1.batch;
            let idx: Vec<usize> = (0..bs).map(|_| g.random_range(0..n)).collect();
            let b = batch(&p, &[], k, &idx, &dev, &plain);
            let ts: Vec<f64> = (0..bs).map(|_| g.random_range(T_MIN..T_MAX)).collect();
            let zeta = normal(bs * ad, g);
            let noisy: Vec<f32> = (0..bs * ad)
                .map(|i| {
                    (vp.alpha(ts[i / ad]) * f64::from(b.a_host[i]) + vp.sigma(ts[i / ad]) * f64::from(zeta[i])) as f32
                })
                .collect();
            let t = tensor2(ts.iter().map(|v| *v as f32).collect(), [bs, 1], &dev);
            let m = masks(nets.bc.blocks(), bs, c.phase1.net.hidden, c.phase1.net.dropout, g, &dev);
            let eps = nets.bc.forward(tensor2(noisy, [bs, ad], &dev), b.s, t, &m);
            let loss = (eps - tensor2(zeta, [bs, ad], &dev)).powi_scalar(2).sum_dim(1).mean();
            let l = scalar(loss.clone());
            let grads = GradientsParams::from_grads(loss.backward(), &nets.bc);
            nets.bc = nets.bc_opt.step(c.phase1.lr, nets.bc, grads);
            self.after_step(ctx, &nets, &mut state, c.phase1.steps, &[("bc_loss", l)])?;
        }
        // Phase 1b: K in-support actions per dataset state with DPM-Solver, in chunks.
        if state.phase == 1 {
            let bc = nets.bc.valid();
            let mut beh = Vec::with_capacity(n * k * ad);
            let chunk = c.phase1.chunk;
            let mut start = 0;
            while start < n {
                self.stop_or_fail(ctx, &nets, &state)?;
                let end = (start + chunk).min(n);
                let rows = (end - start) * k;
                let mut s_rep: Vec<f32> = Vec::with_capacity(rows * od);
                for i in start..end {
                    for _ in 0..k {
                        s_rep.extend_from_slice(&p.observations[i * od..(i + 1) * od]);
                    }
                }
                let s = tensor2(s_rep, [rows, od], &plain);
                let mut x = normal(rows * ad, &mut state.rng);
                dpm_solver(&vp, &mut x, c.phase1.solver_steps, |xs, t| {
                    host(bc.forward(
                        tensor2(xs.to_vec(), [rows, ad], &plain),
                        s.clone(),
                        tensor2(vec![t as f32; rows], [rows, 1], &plain),
                        &None,
                    ))
                });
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
            ctx.save_checkpoint("behaviour", state.global, nets.encode(&state)?, false)?;
        }

        // Phase 2: both stacks, one step each per iteration.
        let p2 = &c.phase2;
        let gamma = c.gamma;
        while state.phase == 2 && state.step < p2.steps {
            self.stop_or_fail(ctx, &nets, &state)?;
            let g = &mut state.rng;
            let bs = p2.batch;
            let idx: Vec<usize> = (0..bs).map(|_| g.random_range(0..n)).collect();
            let b = batch(&p, &nets.beh, k, &idx, &dev, &plain);
            let anchors: Vec<usize> = sample(g, p2.subset, p2.anchors).into_vec();
            let m = p2.subset;

            // Reward stack.
            let z = nets.reward.enc.forward(b.s.clone(), attn_mask(&enc, bs, od, g, &dev));
            let frozen = nets.reward.valid();
            let v_next = to_ad(frozen.v.forward(frozen.enc.forward(b.s2_p.clone(), None)), &dev);
            let zbar = nets.reward_t.enc.forward(b.s_p.clone(), None);
            let qbar = to_ad(
                nets.reward_t.q_agg(Tensor::cat(vec![zbar.clone(), b.a_p.clone()], 1)),
                &dev,
            );
            let l_v = expectile_loss(qbar - nets.reward.v.forward(z.clone()), c.expectile);
            let y = (b.r.clone() + b.mask.clone() * v_next * gamma).detach();
            let za = Tensor::cat(vec![z.clone(), b.a.clone()], 1);
            let l_q = ((nets.reward.q[0].forward(za.clone()) - y.clone()).powi_scalar(2).mean()
                + (nets.reward.q[1].forward(za) - y).powi_scalar(2).mean())
                * 0.5;
            let zbar_h = host(zbar.narrow(0, 0, m));
            let grid = q_grid_input(&zbar_h, &b.beh, &anchors, m, k, zd, ad);
            let qg = host(
                nets.reward_t
                    .q_agg(tensor2(grid, [anchors.len() * k * m, zd + ad], &plain)),
            );
            let nb = neighbourhood(&qg, &anchors, k, m);
            let l_c = contrastive_loss(z.narrow(0, 0, m), &anchors, &nb, p2.eta, p2.nu, &dev);
            let (lv, lq, lc) = (scalar(l_v.clone()), scalar(l_q.clone()), scalar(l_c.clone()));
            let loss = l_v + l_q + l_c * p2.delta;
            let grads = GradientsParams::from_grads(loss.backward(), &nets.reward);
            nets.reward = nets.reward_opt.step(p2.lr, nets.reward, grads);
            nets.reward_t = ema::update(nets.reward_t, &nets.reward.valid(), c.tau);

            // Cost stack.
            let z = nets.cost.enc.forward(b.s.clone(), attn_mask(&enc, bs, od, g, &dev));
            let frozen = nets.cost.valid();
            let v_next = to_ad(frozen.v_low.forward(frozen.enc.forward(b.s2_p.clone(), None)), &dev);
            let zbar = nets.cost_t.enc.forward(b.s_p.clone(), None);
            let qbar = to_ad(
                nets.cost_t.q_agg(Tensor::cat(vec![zbar.clone(), b.a_p.clone()], 1)),
                &dev,
            );
            let l_low = safe_expectile_loss(qbar.clone() - nets.cost.v_low.forward(z.clone()), c.expectile);
            let l_up = expectile_loss(qbar - nets.cost.v_up.forward(z.clone()), c.expectile);
            let h = b.h.clone();
            let y_h = ((h.clone() * (1.0 - gamma) + v_next.max_pair(h.clone()) * gamma) * b.mask.clone()
                + h * (b.mask.clone().neg() + 1.0))
                .detach();
            let za = Tensor::cat(vec![z.clone(), b.a.clone()], 1);
            let l_qh = ((nets.cost.q[0].forward(za.clone()) - y_h.clone()).powi_scalar(2).mean()
                + (nets.cost.q[1].forward(za) - y_h).powi_scalar(2).mean())
                * 0.5;
            let zbar_h = host(zbar.narrow(0, 0, m));
            let grid = q_grid_input(&zbar_h, &b.beh, &anchors, m, k, zd, ad);
            let qg = host(
                nets.cost_t
                    .q_agg(tensor2(grid, [anchors.len() * k * m, zd + ad], &plain)),
            );
            let nb = neighbourhood(&qg, &anchors, k, m);
            let l_ch = contrastive_loss(z.narrow(0, 0, m), &anchors, &nb, p2.eta, p2.nu, &dev);
            let (llow, lup, lqh, lch) = (
                scalar(l_low.clone()),
                scalar(l_up.clone()),
                scalar(l_qh.clone()),
                scalar(l_ch.clone()),
            );
            let loss = l_low + l_up + l_qh + l_ch * p2.delta;
            let grads = GradientsParams::from_grads(loss.backward(), &nets.cost);
            nets.cost = nets.cost_opt.step(p2.lr, nets.cost, grads);
            nets.cost_t = ema::update(nets.cost_t, &nets.cost.valid(), c.tau);
            let sc = [
                ("v_r_loss", lv),
                ("q_r_loss", lq),
                ("contrastive_r", lc),
                ("v_low_loss", llow),
                ("v_up_loss", lup),
                ("q_h_loss", lqh),
                ("contrastive_h", lch),
            ];
            self.after_step(ctx, &nets, &mut state, p2.steps, &sc)?;
        }
        if state.phase == 2 {
            state.phase = 3;
            state.step = 0;
            ctx.save_checkpoint("critics", state.global, nets.encode(&state)?, false)?;
        }

        // Phase 3: three weighted diffusion policies on the frozen phase-2 networks.
        let p3 = &c.phase3;
        // The phase-2 networks are frozen now: plain-device copies for no-grad forwards.
        let (frozen_r, frozen_c) = (nets.reward.valid(), nets.cost.valid());
        while state.phase == 3 && state.step < p3.steps {
            self.stop_or_fail(ctx, &nets, &state)?;
            let g = &mut state.rng;
            let bs = p3.batch;
            let idx: Vec<usize> = (0..bs).map(|_| g.random_range(0..n)).collect();
            let b = batch(&p, &[], k, &idx, &dev, &plain);
            let zr_p = frozen_r.enc.forward(b.s_p.clone(), None);
            let zh_p = frozen_c.enc.forward(b.s_p.clone(), None);
            let q_r = host(nets.reward_t.q_agg(Tensor::cat(
                vec![nets.reward_t.enc.forward(b.s_p.clone(), None), b.a_p.clone()],
                1,
            )));
            let v_r = host(frozen_r.v.forward(zr_p.clone()));
            let q_h = host(nets.cost_t.q_agg(Tensor::cat(
                vec![nets.cost_t.enc.forward(b.s_p.clone(), None), b.a_p.clone()],
                1,
            )));
            let v_low = host(frozen_c.v_low.forward(zh_p.clone()));
            let (zr, zh) = (to_ad(zr_p, &dev), to_ad(zh_p, &dev));
            let (cr, ch) = (p3.reward_weight_clip as f32, p3.cost_weight_clip as f32);
            let mut w = [Vec::with_capacity(bs), Vec::with_capacity(bs), Vec::with_capacity(bs)];
            for i in 0..bs {
                let (a_r, a_h) = (q_r[i] - v_r[i], q_h[i] - v_low[i]);
                let (wr, mut wh, mut wto) = (
                    clipped_exp(p3.iota_r as f32 * a_r, cr),
                    clipped_exp(-(p3.iota_h as f32) * a_h, ch),
                    if q_h[i] <= 0.0 {
                        clipped_exp(p3.iota_to as f32 * a_r, cr)
                    } else {
                        0.0
                    },
                );
                if p3.state_masks {
                    if v_low[i] > 0.0 {
                        wto = 0.0;
                    } else {
                        wh = 0.0;
                    }
                }
                w[0].push(wr);
                w[1].push(wh);
                w[2].push(wto);
            }
            let conds = [zr.clone(), zh.clone(), Tensor::cat(vec![zr, zh], 1)];
            let mut losses = [0.0f64; 3];
            for (pi_i, cond) in conds.into_iter().enumerate() {
                let zeta = normal(bs * ad, g);
                let j: Vec<usize> = (0..bs).map(|_| g.random_range(0..sched.steps())).collect();
                let mut noisy = Vec::new();
                sched.noise(&b.a_host, &zeta, &j, ad, &mut noisy);
                let t = tensor2(j.iter().map(|&x| x as f32).collect(), [bs, 1], &dev);
                let mk = masks(nets.pi[pi_i].blocks(), bs, p3.net.hidden, p3.net.dropout, g, &dev);
                let eps = nets.pi[pi_i].forward(tensor2(noisy, [bs, ad], &dev), cond, t, &mk);
                let err = (eps - tensor2(zeta, [bs, ad], &dev)).powi_scalar(2).sum_dim(1);
                let loss = (err * tensor2(std::mem::take(&mut w[pi_i]), [bs, 1], &dev)).mean();
                losses[pi_i] = scalar(loss.clone());
                let net = nets.pi[pi_i].clone();
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                let kk = state.step.min(p3.lr_decay_steps) as f64 / p3.lr_decay_steps.max(1) as f64;
                let lr = p3.lr * 0.5 * (1.0 + (std::f64::consts::PI * kk).cos());
                nets.pi[pi_i] = nets.pi_opt[pi_i].step(lr, net, grads);
                nets.pi_ema[pi_i] = ema::update(nets.pi_ema[pi_i].clone(), &nets.pi[pi_i], p3.actor_tau);
            }
            let sc = [
                ("pi_r_loss", losses[0]),
                ("pi_h_loss", losses[1]),
                ("pi_to_loss", losses[2]),
            ];
            self.after_step(ctx, &nets, &mut state, p3.steps, &sc)?;
        }
        state.phase = 4;
        ctx.save_checkpoint("policies", state.global, nets.encode(&state)?, true)?;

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
        for (name, pi) in PI_NAMES.iter().zip(&nets.pi_ema) {
            files.push((format!("{name}.bpk"), checkpoint::module_bytes(&pi.valid())?));
        }
        Ok(TrainOutcome {
            artifact: Artifact {
                files,
                serving: json!({
                    "obs_dim": od, "act_dim": ad, "encoder": enc, "critic_hidden": c.phase2.critic_hidden,
                    "policy_net": c.phase3.net, "diffusion_steps": c.diffusion_steps, "sampler_noise": c.sampler_noise,
                    "candidates": c.candidates, "action_mid": p.action_mid, "action_half": p.action_half,
                    "reward_scale": p.reward_scale, "gate": "all",
                }),
            },
            result: json!({"steps": state.global, "final": state.scalars, "transitions": n, "behaviour_actions": k}),
        })
    }
}
