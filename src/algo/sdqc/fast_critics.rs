//! Phase 2 on the training fast path (`train_engine: "fast"` with the MLP encoder): each stack
//! (encoder, Q ensemble, value heads) as one flat parameter vector with its target copy and
//! Adam state; losses and gradients written out by hand, the same as the burn code in
//! `train.rs` computes them (the golden test holds the two within 1e-4). The ATN encoder
//! trains on burn.

use super::contrastive::{Neighbourhood, neighbourhood, q_grid_input};
use super::nets::{CostStack, RewardStack};
use crate::algo::iql::{CostEnsemble, hj_target};
use crate::algo::nn::fasttrain::LayoutError;
use crate::algo::nn::fasttrain::adam::Adam;
use crate::algo::nn::fasttrain::flat::{flatten, unflatten};
use crate::algo::nn::fasttrain::mlp::{MlpLayout, MlpWork};
use crate::algo::nn::frozen::kernels::{concat_rows, matmul_t, unit_rows};

/// Which stack: the Q aggregate (min for reward, max for cost) and the value heads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// V_r by expectile.
    Reward,
    /// V_h^low by reverse expectile, V_h^up by expectile.
    Cost,
}

/// Flat layout of a stack in burn's visit order: encoder MLP, Q₀, Q₁, value head(s).
#[derive(Debug, Clone)]
struct Layout {
    enc: MlpLayout,
    q: [MlpLayout; 2],
    heads: Vec<MlpLayout>,
    total: usize,
    sizes: Vec<usize>,
}

impl Layout {
    fn new(kind: Kind, obs: usize, act: usize, enc_h: usize, z: usize, ch: usize) -> Self {
        let (mut at, mut sizes) = (0, Vec::new());
        let enc = MlpLayout::new(&[obs, enc_h, enc_h, z], true, &mut at, &mut sizes);
        let q0 = MlpLayout::new(&[z + act, ch, ch, 1], true, &mut at, &mut sizes);
        let q1 = MlpLayout::new(&[z + act, ch, ch, 1], true, &mut at, &mut sizes);
        let n_heads = if kind == Kind::Reward { 1 } else { 2 };
        let heads = (0..n_heads)
            .map(|_| MlpLayout::new(&[z, ch, ch, 1], true, &mut at, &mut sizes))
            .collect();
        Self {
            enc,
            q: [q0, q1],
            heads,
            total: at,
            sizes,
        }
    }
}

/// One minibatch of phase 2 (host buffers, as `train.rs` gathers them).
pub struct CriticBatch<'a> {
    pub rows: usize,
    pub s: &'a [f32],
    pub s2: &'a [f32],
    pub a: &'a [f32],
    /// r (reward stack) or h (cost stack), per row.
    pub signal: &'a [f32],
    pub mask: &'a [f32],
    /// Behaviour actions of the batch rows [rows × K × A].
    pub beh: &'a [f32],
    pub anchors: &'a [usize],
}

/// Hyperparameters the step needs.
#[derive(Debug, Clone, Copy)]
pub struct Hyper {
    pub gamma: f64,
    pub expectile: f64,
    pub k: usize,
    pub subset: usize,
    pub eta: f64,
    pub nu: f64,
    pub delta: f64,
    pub lr: f64,
    pub tau: f64,
    pub cost_ensemble: CostEnsemble,
}

#[derive(Default)]
struct Work {
    enc: MlpWork,
    enc_t: MlpWork,
    q: [MlpWork; 2],
    head: [MlpWork; 2],
    aux: MlpWork,
    z: Vec<f32>,
    norms: Vec<f32>,
    zbar: Vec<f32>,
    za: Vec<f32>,
    dz: Vec<f32>,
    dx: Vec<f32>,
    d1: Vec<f32>,
    v_next: Vec<f32>,
    qbar: Vec<f32>,
    grid: Vec<f32>,
}

/// One stack on the fast path.
pub struct FastStack {
    kind: Kind,
    l: Layout,
    obs: usize,
    act: usize,
    z: usize,
    enc_h: usize,
    ch: usize,
    pub p: Vec<f32>,
    pub target: Vec<f32>,
    pub adam: Adam,
    grad: Vec<f32>,
    w: Work,
    threads: usize,
}

/// ∂/∂v of z = v/‖v‖ applied to dz, in place (dz ← (dz − z·(z·dz))/‖v‖).
fn unit_rows_back(dz: &mut [f32], z: &[f32], norms: &[f32], width: usize) {
    for ((d, zr), &n) in dz.chunks_exact_mut(width).zip(z.chunks_exact(width)).zip(norms) {
        if n <= 1e-12 {
            d.iter_mut().for_each(|x| *x /= 1e-12);
            continue;
        }
        let dot: f32 = d.iter().zip(zr).map(|(a, b)| a * b).sum();
        for (x, zz) in d.iter_mut().zip(zr) {
            *x = (*x - zz * dot) / n;
        }
    }
}

impl FastStack {
    fn build(
        kind: Kind,
        (p, sizes): (Vec<f32>, Vec<usize>),
        target: Vec<f32>,
        (obs, act, enc_h, z, ch): (usize, usize, usize, usize, usize),
    ) -> Result<Self, LayoutError> {
        let l = Layout::new(kind, obs, act, enc_h, z, ch);
        if sizes != l.sizes || target.len() != l.total {
            return Err(LayoutError::Layout {
                what: "critic stack",
                got: sizes,
                expected: l.sizes.clone(),
            });
        }
        Ok(Self {
            kind,
            obs,
            act,
            z,
            enc_h,
            ch,
            adam: Adam::new(p.len()),
            grad: vec![0.0; p.len()],
            p,
            target,
            l,
            w: Work::default(),
            threads: rayon::current_num_threads(),
        })
    }

    /// (obs, act, encoder hidden, z, critic hidden) — what the constructors take.
    pub fn dims(&self) -> (usize, usize, usize, usize, usize) {
        (self.obs, self.act, self.enc_h, self.z, self.ch)
    }

    pub fn reward(
        online: &RewardStack,
        target: &RewardStack,
        dims: (usize, usize, usize, usize, usize),
    ) -> Result<Self, LayoutError> {
        Self::build(Kind::Reward, flatten(online), flatten(target).0, dims)
    }

    pub fn cost(
        online: &CostStack,
        target: &CostStack,
        dims: (usize, usize, usize, usize, usize),
    ) -> Result<Self, LayoutError> {
        Self::build(Kind::Cost, flatten(online), flatten(target).0, dims)
    }

    pub fn write_reward(
        &self,
        online: RewardStack,
        target: RewardStack,
    ) -> Result<(RewardStack, RewardStack), LayoutError> {
        Ok((unflatten(online, &self.p)?, unflatten(target, &self.target)?))
    }

    pub fn write_cost(&self, online: CostStack, target: CostStack) -> Result<(CostStack, CostStack), LayoutError> {
        Ok((unflatten(online, &self.p)?, unflatten(target, &self.target)?))
    }

    /// z = unit(enc(s)) into `w.z` (online, activations kept for the backward pass when
    /// `grad`) or `w.zbar` (target); no-grad evaluations keep nothing.
    fn encode(&mut self, target: bool, s: &[f32], rows: usize, grad: bool) {
        let (params, work) = if target {
            (&self.target, &mut self.w.enc_t)
        } else {
            (&self.p, &mut self.w.enc)
        };
        if grad {
            self.l.enc.forward(params, work, s, rows, self.threads);
        } else {
            self.l.enc.infer(params, work, s, rows, self.threads);
        }
        let dst = if target { &mut self.w.zbar } else { &mut self.w.z };
        dst.clear();
        dst.extend_from_slice(&work.out);
        unit_rows(dst, self.z, grad.then_some(&mut self.w.norms));
    }

    /// Aggregate of the target Q ensemble (min for reward, max for cost) on rows `za`.
    fn q_agg_target(&mut self, za: &[f32], rows: usize, cost: CostEnsemble) -> Vec<f32> {
        let mut out = Vec::with_capacity(rows);
        self.l.q[0].infer(&self.target, &mut self.w.q[0], za, rows, self.threads);
        self.l.q[1].infer(&self.target, &mut self.w.q[1], za, rows, self.threads);
        for r in 0..rows {
            let (a, b) = (self.w.q[0].out[r], self.w.q[1].out[r]);
            out.push(match self.kind {
                Kind::Reward => a.min(b),
                Kind::Cost => cost.combine(a, b),
            });
        }
        out
    }

    /// One step of L_V (+ L_V^up) + L_Q + δ·L_θ; returns the loss parts in the order the
    /// burn path reports them (reward: v, q, contrastive; cost: v_low, v_up, q, contrastive).
    pub fn step(&mut self, b: &CriticBatch<'_>, hp: &Hyper) -> Vec<f64> {
        let parts = self.loss_and_grad(b, hp);
        self.adam.step(&mut self.p, &self.grad, hp.lr);
        crate::algo::nn::fasttrain::ema(&mut self.target, &self.p, hp.tau);
        parts
    }

    /// The gradient of the last [`FastStack::loss_and_grad`] (flat, burn's visit order).
    pub fn grad(&self) -> &[f32] {
        &self.grad
    }

    /// The loss parts of [`FastStack::step`] and the gradient (in `grad()`), no update.
    pub fn loss_and_grad(&mut self, b: &CriticBatch<'_>, hp: &Hyper) -> Vec<f64> {
        let (rows, zd, ad, th) = (b.rows, self.z, self.act, self.threads);
        debug_assert_eq!(b.s.len(), rows * self.obs);
        self.grad.fill(0.0);
        // Next-state value from the online (pre-step) parameters, no gradient.
        self.encode(false, b.s2, rows, false);
        let z2 = std::mem::take(&mut self.w.z);
        self.l.heads[0].infer(&self.p, &mut self.w.aux, &z2, rows, th);
        self.w.v_next.clear();
        self.w.v_next.extend_from_slice(&self.w.aux.out);
        self.w.z = z2;
        // Target encoder and Q aggregate on the data actions.
        self.encode(true, b.s, rows, false);
        let zbar = std::mem::take(&mut self.w.zbar);
        let mut za = std::mem::take(&mut self.w.za);
        concat_rows(&zbar, zd, b.a, ad, rows, &mut za);
        let qbar = self.q_agg_target(&za, rows, hp.cost_ensemble);
        // Contrastive distances on the target grid.
        let (m, k) = (hp.subset, hp.k);
        let mut grid = std::mem::take(&mut self.w.grid);
        q_grid_input(&zbar, b.beh, b.anchors, m, k, zd, ad, &mut grid);
        let qg = self.q_agg_target(&grid, b.anchors.len() * k * m, hp.cost_ensemble);
        let nb = neighbourhood(&qg, b.anchors, k, m);
        self.w.grid = grid;
        self.w.zbar = zbar;
        self.w.qbar = qbar;

        // Online encoder with gradient.
        self.encode(false, b.s, rows, true);
        let z = std::mem::take(&mut self.w.z);
        let mut dz = std::mem::take(&mut self.w.dz);
        dz.clear();
        dz.resize(rows * zd, 0.0);
        let mut parts = Vec::new();
        // Value heads.
        let taus: Vec<(f64, bool)> = match self.kind {
            Kind::Reward => vec![(hp.expectile, false)],
            Kind::Cost => vec![(hp.expectile, true), (hp.expectile, false)],
        };
        for (hi, (tau, reverse)) in taus.into_iter().enumerate() {
            let (head, work) = (&self.l.heads[hi], &mut self.w.head[hi]);
            head.forward(&self.p, work, &z, rows, th);
            let mut d = Vec::with_capacity(rows);
            let mut loss = 0.0f64;
            for r in 0..rows {
                let u = self.w.qbar[r] - work.out[r];
                let pos = if reverse { u < 0.0 } else { u > 0.0 };
                let wgt = if pos { tau } else { 1.0 - tau } as f32;
                loss += f64::from(wgt * u * u);
                d.push(-2.0 * wgt * u / rows as f32);
            }
            parts.push(loss / rows as f64);
            head.backward(&self.p, &mut self.grad, work, &d, Some(&mut self.w.dx), th);
            for (a, b) in dz.iter_mut().zip(&self.w.dx) {
                *a += b;
            }
        }
        // Q ensemble on [z, a] against the Bellman / safety target.
        let g = hp.gamma as f32;
        let y: Vec<f32> = (0..rows)
            .map(|r| {
                let (sig, mask, vn) = (b.signal[r], b.mask[r], self.w.v_next[r]);
                match self.kind {
                    Kind::Reward => sig + mask * vn * g,
                    Kind::Cost => hj_target(sig, vn, mask, g),
                }
            })
            .collect();
        concat_rows(&z, zd, b.a, ad, rows, &mut za);
        let mut q_loss = 0.0f64;
        for qi in 0..2 {
            let (q, work) = (&self.l.q[qi], &mut self.w.q[qi]);
            q.forward(&self.p, work, &za, rows, th);
            let mut d = Vec::with_capacity(rows);
            let mut loss = 0.0f64;
            for (o, t) in work.out.iter().zip(&y) {
                let e = o - t;
                loss += f64::from(e * e);
                d.push(e / rows as f32); // 0.5 · 2e / B
            }
            q_loss += 0.5 * loss / rows as f64;
            q.backward(&self.p, &mut self.grad, work, &d, Some(&mut self.w.dx), th);
            let w = zd + ad;
            for r in 0..rows {
                for c in 0..zd {
                    dz[r * zd + c] += self.w.dx[r * w + c];
                }
            }
        }
        self.w.za = za;
        parts.push(q_loss);
        // Contrastive loss on the subset's online embeddings.
        let lc = contrastive_back(&z, zd, b.anchors, &nb, hp, &mut dz, &mut self.w.d1);
        parts.push(lc);
        unit_rows_back(&mut dz, &z, &self.w.norms, zd);
        self.l
            .enc
            .backward(&self.p, &mut self.grad, &mut self.w.enc, &dz, None, th);
        self.w.z = z;
        self.w.dz = dz;
        parts
    }
}

/// L_θ of `contrastive::contrastive_loss` (mean over anchors) and δ·∂L_θ/∂z added to `dz`.
fn contrastive_back(
    z: &[f32],
    zd: usize,
    anchors: &[usize],
    nb: &Neighbourhood,
    hp: &Hyper,
    dz: &mut [f32],
    scratch: &mut Vec<f32>,
) -> f64 {
    let (i_n, m) = (anchors.len(), nb.m);
    let za: Vec<f32> = anchors.iter().flat_map(|&a| z[a * zd..(a + 1) * zd].to_vec()).collect();
    scratch.clear();
    scratch.resize(i_n * m, 0.0);
    matmul_t(scratch, &za, false, &z[..m * zd], true, (i_n, zd, m), false, 1);
    let nu = hp.nu as f32;
    let mut loss = 0.0f64;
    for (i, &a) in anchors.iter().enumerate() {
        let row = &mut scratch[i * m..(i + 1) * m];
        for (j, v) in row.iter_mut().enumerate() {
            let d = f64::from(nb.d[i * m + j]);
            let offset = if j == a {
                -1e9
            } else if j == nb.positives[i] {
                (-d / hp.eta) as f32
            } else {
                (1.0 - (-d / hp.eta).exp() + 1e-8).ln() as f32
            };
            *v = *v / nu + offset;
        }
        let mx = row.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v));
        let sum: f32 = row.iter().map(|v| (v - mx).exp()).sum();
        let lse = sum.ln() + mx;
        loss += f64::from(lse - row[nb.positives[i]]);
        // d logits = (softmax − onehot)/I, then d sim = d logits / ν, scaled by δ.
        let scale = hp.delta as f32 / (i_n as f32 * nu);
        for (j, v) in row.iter_mut().enumerate() {
            let sm = (*v - mx).exp() / sum;
            *v = (sm - if j == nb.positives[i] { 1.0 } else { 0.0 }) * scale;
        }
    }
    // sim = za·z_mᵀ: d za = d sim · z_m, d z_m = d simᵀ · za.
    let mut dza = vec![0.0f32; i_n * zd];
    matmul_t(&mut dza, scratch, false, &z[..m * zd], false, (i_n, m, zd), false, 1);
    matmul_t(&mut dz[..m * zd], scratch, true, &za, false, (m, i_n, zd), true, 1);
    for (i, &a) in anchors.iter().enumerate() {
        for c in 0..zd {
            dz[a * zd + c] += dza[i * zd + c];
        }
    }
    loss / i_n as f64
}

#[cfg(test)]
mod tests {
    use crate::algo::nn::fasttrain::testing::{grads_of, rel_err};
    use burn::module::Module;
    use burn::tensor::Device;

    use super::*;
    use crate::algo::nn::encoder::{EncoderKind, EncoderShape};
    use crate::algo::nn::{normal, tensor2};
    use crate::algo::sdqc::critic_losses::{StackBatch, cost_loss, reward_loss};
    use crate::rng::rng;

    /// Loss parts and the whole stack's gradient against the burn losses of `critic_losses`
    /// on the same parameters and batch, for both stacks.
    #[test]
    fn stack_losses_and_gradients_match_burn_autodiff() {
        let (dev, plain) = (Device::flex().autodiff(), Device::flex());
        let (obs, act, rows, k, subset) = (6, 2, 48, 3, 16);
        let enc = EncoderShape {
            kind: EncoderKind::Mlp,
            hidden: 12,
            z_dim: 5,
            heads: 2,
            head_dim: 4,
            dropout: 0.0,
            fourier_std: 1.0,
        };
        let ch = 10;
        let mut g = rng(11);
        let hp = Hyper {
            gamma: 0.9,
            expectile: 0.8,
            k,
            subset,
            eta: 1.0,
            nu: 0.1,
            delta: 0.7,
            lr: 1e-3,
            tau: 0.005,
            cost_ensemble: CostEnsemble::Max,
        };
        let s = normal(rows * obs, &mut g);
        let s2 = normal(rows * obs, &mut g);
        let a: Vec<f32> = normal(rows * act, &mut g).iter().map(|v| v.tanh()).collect();
        let beh: Vec<f32> = normal(rows * k * act, &mut g).iter().map(|v| v.tanh()).collect();
        let r = normal(rows, &mut g);
        let h: Vec<f32> = (0..rows).map(|i| if i % 3 == 0 { 25.0 } else { -1.0 }).collect();
        let mask: Vec<f32> = (0..rows).map(|i| if i % 7 == 0 { 0.0 } else { 1.0 }).collect();
        let anchors = [1usize, 4, 9, 15];
        let batch = |signal: &[f32]| StackBatch {
            s: tensor2(s.clone(), [rows, obs], &dev),
            a: tensor2(a.clone(), [rows, act], &dev),
            s_p: tensor2(s.clone(), [rows, obs], &plain),
            s2_p: tensor2(s2.clone(), [rows, obs], &plain),
            a_p: tensor2(a.clone(), [rows, act], &plain),
            signal: tensor2(signal.to_vec(), [rows, 1], &dev),
            mask: tensor2(mask.clone(), [rows, 1], &dev),
            beh: &beh,
            anchors: &anchors,
            attn: None,
        };
        let mut cb = CriticBatch {
            rows,
            s: &s,
            s2: &s2,
            a: &a,
            signal: &r,
            mask: &mask,
            beh: &beh,
            anchors: &anchors,
        };
        let dims = (obs, act, enc.hidden, enc.z_dim, ch);
        let check = |ours: &[f32], theirs: &[f32], parts: &[f64], burn_parts: &[f64], what: &str| {
            for (p, q) in parts.iter().zip(burn_parts) {
                assert!(
                    (p - q).abs() <= 1e-4 * q.abs().max(1e-2),
                    "{what}: parts {parts:?} vs {burn_parts:?}"
                );
            }
            assert_eq!(ours.len(), theirs.len());
            assert!(theirs.iter().any(|v| *v != 0.0));
            let e = rel_err(ours, theirs);
            assert!(e < 1e-4, "{what}: gradient rel err {e}");
        };

        let online = RewardStack::new(obs, act, &enc, ch, &mut g, &dev);
        // A target that differs from the online stack, as it does after a few steps.
        let target = crate::algo::nn::ema::update(
            online.valid(),
            &RewardStack::new(obs, act, &enc, ch, &mut g, &plain),
            0.3,
        );
        let (loss, parts) = reward_loss(&online, &target, batch(&r), &hp, &dev, &plain);
        let grads = loss.backward();
        let burn_grad = grads_of(&online, &grads);
        let mut fast = FastStack::reward(&online, &target, dims).unwrap();
        let ours = fast.loss_and_grad(&cb, &hp);
        check(fast.grad(), &burn_grad, &ours, &parts, "reward");

        let online = CostStack::new(obs, act, &enc, ch, &mut g, &dev);
        let target =
            crate::algo::nn::ema::update(online.valid(), &CostStack::new(obs, act, &enc, ch, &mut g, &plain), 0.3);
        cb.signal = &h;
        for e in [CostEnsemble::Max, CostEnsemble::Mean] {
            let hp = Hyper { cost_ensemble: e, ..hp };
            let (loss, parts) = cost_loss(&online, &target, batch(&h), &hp, &dev, &plain);
            let grads = loss.backward();
            let burn_grad = grads_of(&online, &grads);
            let mut fast = FastStack::cost(&online, &target, dims).unwrap();
            let ours = fast.loss_and_grad(&cb, &hp);
            check(fast.grad(), &burn_grad, &ours, &parts, &format!("cost, {e:?}"));
        }
        let _ = online.num_params();
    }
}
