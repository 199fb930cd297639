//! FISOR's critics on the training fast path (`train_engine: "fast"`): Q_r ×2, V_r, Q_h ×2,
//! V_h as one flat parameter vector in burn's visit order, with its EMA target copy and Adam
//! state; the losses of `train::critic_loss` with their gradients written out by hand (the
//! golden test holds the two within 1e-4):
//!
//!   L = E[w_τ(Q̄_r − V_r)²] + ½Σ_k E[(Q_r,k − y_r)²] + E[w̃_τc(Q̄_h − V_h)²] + ½Σ_k E[(Q_h,k − y_h)²]
//!
//! with Q̄ from the target critics (min over Q_r, max over Q_h), y_r = r + γ·mask·V_r(s') and
//! y_h = [(1−γ)h + γ·max(h, V_h(s'))]·mask + h·(1−mask), the values at s' from the current
//! (frozen) critics.

use super::nets::Critics;
use crate::algo::iql::{CostEnsemble, hj_target};
use crate::algo::nn::fasttrain::LayoutError;
use crate::algo::nn::fasttrain::adam::Adam;
use crate::algo::nn::fasttrain::ema;
use crate::algo::nn::fasttrain::flat::{flatten, unflatten};
use crate::algo::nn::fasttrain::mlp::{MlpLayout, MlpWork};
use crate::algo::nn::frozen::kernels::concat_rows;

/// One critic minibatch (host buffers, as `train.rs` gathers them).
pub struct Batch<'a> {
    pub rows: usize,
    pub s: &'a [f32],
    pub s2: &'a [f32],
    pub a: &'a [f32],
    pub r: &'a [f32],
    pub h: &'a [f32],
    pub mask: &'a [f32],
}

#[derive(Debug, Clone, Copy)]
pub struct Hyper {
    pub gamma: f64,
    pub expectile: f64,
    pub cost_expectile: f64,
    pub cost_ensemble: CostEnsemble,
    pub lr: f64,
    pub tau: f64,
}

/// Index of each network in the layout (burn's visit order of `Critics`).
const QR: [usize; 2] = [0, 1];
const VR: usize = 2;
const QH: [usize; 2] = [3, 4];
const VH: usize = 5;

pub struct FastCritics {
    nets: Vec<MlpLayout>,
    obs: usize,
    act: usize,
    pub p: Vec<f32>,
    pub target: Vec<f32>,
    pub adam: Adam,
    grad: Vec<f32>,
    work: Vec<MlpWork>,
    aux: MlpWork,
    sa: Vec<f32>,
    d: Vec<f32>,
    threads: usize,
}

fn mean_sq_weighted(u: &[f32], w: impl Fn(f32) -> f32) -> f64 {
    u.iter().map(|&x| f64::from(w(x) * x * x)).sum::<f64>() / u.len().max(1) as f64
}

impl FastCritics {
    /// From the burn critics and their target (which must have the shape `hidden` × `layers`).
    pub fn new(
        critics: &Critics,
        target: &Critics,
        (obs, act, hidden, layers): (usize, usize, usize, usize),
        mish: bool,
    ) -> Result<Self, LayoutError> {
        let (mut at, mut sizes) = (0, Vec::new());
        let dims = |input: usize| {
            let mut d = vec![input];
            d.extend(std::iter::repeat_n(hidden, layers));
            d.push(1);
            d
        };
        let mut nets = Vec::with_capacity(6);
        for input in [obs + act, obs + act, obs, obs + act, obs + act, obs] {
            nets.push(MlpLayout::new(&dims(input), mish, &mut at, &mut sizes));
        }
        let (p, psizes) = flatten(critics);
        let (t, _) = flatten(target);
        if psizes != sizes || t.len() != at {
            return Err(LayoutError::Layout {
                what: "FISOR critics",
                got: psizes,
                expected: sizes,
            });
        }
        Ok(Self {
            nets,
            obs,
            act,
            grad: vec![0.0; at],
            adam: Adam::new(at),
            p,
            target: t,
            work: (0..6).map(|_| MlpWork::default()).collect(),
            aux: MlpWork::default(),
            sa: Vec::new(),
            d: Vec::new(),
            threads: rayon::current_num_threads(),
        })
    }

    /// The current parameters and target written into burn modules of the same shape.
    pub fn write(&self, critics: Critics, target: Critics) -> Result<(Critics, Critics), LayoutError> {
        Ok((unflatten(critics, &self.p)?, unflatten(target, &self.target)?))
    }

    #[cfg(test)]
    fn grad(&self) -> &[f32] {
        &self.grad
    }

    fn infer(&mut self, net: usize, target: bool, x: &[f32], rows: usize) -> Vec<f32> {
        let params = if target { &self.target } else { &self.p };
        self.nets[net].infer(params, &mut self.aux, x, rows, self.threads);
        self.aux.out[..rows].to_vec()
    }

    /// What the actor's weights read at (s, a): V_h(s), max Q̄_h, min Q̄_r, V_r(s) — values from
    /// the current critics, Q from the target ones, as `train.rs` does.
    pub fn actor_values(&mut self, s: &[f32], a: &[f32], rows: usize) -> [Vec<f32>; 4] {
        let mut sa = std::mem::take(&mut self.sa);
        concat_rows(s, self.obs, a, self.act, rows, &mut sa);
        let v_h = self.infer(VH, false, s, rows);
        let v_r = self.infer(VR, false, s, rows);
        let (h0, h1) = (self.infer(QH[0], true, &sa, rows), self.infer(QH[1], true, &sa, rows));
        let (r0, r1) = (self.infer(QR[0], true, &sa, rows), self.infer(QR[1], true, &sa, rows));
        self.sa = sa;
        let q_h = h0.iter().zip(&h1).map(|(x, y)| x.max(*y)).collect();
        let q_r = r0.iter().zip(&r1).map(|(x, y)| x.min(*y)).collect();
        [v_h, q_h, q_r, v_r]
    }

    /// The loss parts [V_r, Q_r, V_h, Q_h] of `b`, with the gradient left in `self.grad`.
    pub fn loss_and_grad(&mut self, b: &Batch<'_>, hp: &Hyper) -> [f64; 4] {
        let (rows, th) = (b.rows, self.threads);
        let mut sa = std::mem::take(&mut self.sa);
        concat_rows(b.s, self.obs, b.a, self.act, rows, &mut sa);
        let gamma = hp.gamma as f32;
        // No-grad pieces: the targets' aggregates at (s, a) and the current values at s'.
        let (r0, r1) = (self.infer(QR[0], true, &sa, rows), self.infer(QR[1], true, &sa, rows));
        let (h0, h1) = (self.infer(QH[0], true, &sa, rows), self.infer(QH[1], true, &sa, rows));
        let v_r2 = self.infer(VR, false, b.s2, rows);
        let v_h2 = self.infer(VH, false, b.s2, rows);
        let y_r: Vec<f32> = (0..rows).map(|i| b.r[i] + b.mask[i] * v_r2[i] * gamma).collect();
        let y_h: Vec<f32> = (0..rows)
            .map(|i| hj_target(b.h[i], v_h2[i], b.mask[i], gamma))
            .collect();
        self.grad.iter_mut().for_each(|g| *g = 0.0);
        let inv = 1.0 / rows as f32;
        let mut parts = [0.0f64; 4];
        // Value heads: u = Q̄ − V, weight by the sign of u; dL/dV = −2·w·u / B.
        for (slot, net, tau, reverse) in [(0, VR, hp.expectile, false), (2, VH, hp.cost_expectile, true)] {
            let qbar: Vec<f32> = if reverse {
                h0.iter()
                    .zip(&h1)
                    .map(|(x, y)| hp.cost_ensemble.combine(*x, *y))
                    .collect()
            } else {
                r0.iter().zip(&r1).map(|(x, y)| x.min(*y)).collect()
            };
            let tau = tau as f32;
            let weight = |u: f32| {
                let above = if reverse { u < 0.0 } else { u > 0.0 };
                if above { tau } else { 1.0 - tau }
            };
            self.nets[net].forward(&self.p, &mut self.work[net], b.s, rows, th);
            let u: Vec<f32> = (0..rows).map(|i| qbar[i] - self.work[net].out[i]).collect();
            parts[slot] = mean_sq_weighted(&u, weight);
            self.d.clear();
            self.d.extend(u.iter().map(|&x| -2.0 * weight(x) * x * inv));
            self.nets[net].backward(&self.p, &mut self.grad, &mut self.work[net], &self.d, None, th);
        }
        // Q ensembles: ½·Σ_k mean (Q_k − y)²; dL/dQ_k = (Q_k − y) / B.
        for (slot, pair, y) in [(1, QR, &y_r), (3, QH, &y_h)] {
            for net in pair {
                self.nets[net].forward(&self.p, &mut self.work[net], &sa, rows, th);
                let e: Vec<f32> = (0..rows).map(|i| self.work[net].out[i] - y[i]).collect();
                parts[slot] += 0.5 * mean_sq_weighted(&e, |_| 1.0);
                self.d.clear();
                self.d.extend(e.iter().map(|x| x * inv));
                self.nets[net].backward(&self.p, &mut self.grad, &mut self.work[net], &self.d, None, th);
            }
        }
        self.sa = sa;
        parts
    }

    /// One update: loss and gradient, Adam, EMA of the target.
    pub fn step(&mut self, b: &Batch<'_>, hp: &Hyper) -> [f64; 4] {
        let parts = self.loss_and_grad(b, hp);
        self.adam.step(&mut self.p, &self.grad, hp.lr);
        ema(&mut self.target, &self.p, hp.tau);
        parts
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Module;
    use burn::tensor::Device;

    use super::*;
    use crate::algo::fisor::config::FisorConfig;
    use crate::algo::fisor::nets::Prepared;
    use crate::algo::fisor::train::critic_loss;
    use crate::algo::nn::fasttrain::testing::{grads_of, rel_err};
    use crate::algo::nn::mlp::Activation;
    use crate::algo::nn::normal;
    use crate::rng::rng;

    /// Loss parts and every parameter's gradient against the burn loss on the same
    /// parameters and batch, for ReLU and Mish critics.
    #[test]
    fn critic_losses_and_gradients_match_burn_autodiff() {
        let (dev, plain) = (Device::flex().autodiff(), Device::flex());
        let (obs, act, rows, hidden, layers) = (5, 2, 40, 12, 2);
        for activation in [Activation::Relu, Activation::Mish] {
            let mut g = rng(3);
            let n = rows;
            let h: Vec<f32> = (0..n).map(|i| if i % 3 == 0 { 25.0 } else { -1.0 }).collect();
            let p = Prepared {
                obs_dim: obs,
                act_dim: act,
                observations: normal(n * obs, &mut g),
                next_observations: normal(n * obs, &mut g),
                actions: normal(n * act, &mut g).iter().map(|v| v.tanh()).collect(),
                rewards: normal(n, &mut g),
                h: h.clone(),
                masks: (0..n).map(|i| if i % 7 == 0 { 0.0 } else { 1.0 }).collect(),
                action_mid: vec![0.0; act],
                action_half: vec![1.0; act],
                reward_scale: 1.0,
            };
            let mut c = FisorConfig::parse(&serde_json::json!({"preset": "tiny"})).unwrap().0;
            c.expectile = 0.8;
            c.cost_expectile = 0.7;
            c.gamma = 0.9;
            let online = Critics::new(obs, act, hidden, layers, activation, &mut g, &dev);
            let target = crate::algo::nn::ema::update(
                online.valid(),
                &Critics::new(obs, act, hidden, layers, activation, &mut g, &plain),
                0.3,
            );
            let idx: Vec<usize> = (0..n).collect();
            let (loss, parts) = critic_loss(&c, &online, &target, &p, &idx, (&dev, &plain), &mut Vec::new());
            let burn_grad = grads_of(&online, &loss.backward());
            let mut fast = FastCritics::new(
                &online.valid(),
                &target,
                (obs, act, hidden, layers),
                activation == Activation::Mish,
            )
            .unwrap();
            let hp = Hyper {
                gamma: c.gamma,
                expectile: c.expectile,
                cost_expectile: c.cost_expectile,
                cost_ensemble: c.cost_ensemble,
                lr: 1e-3,
                tau: 0.005,
            };
            let ours = fast.loss_and_grad(
                &Batch {
                    rows: n,
                    s: &p.observations,
                    s2: &p.next_observations,
                    a: &p.actions,
                    r: &p.rewards,
                    h: &p.h,
                    mask: &p.masks,
                },
                &hp,
            );
            for (a, b) in ours.iter().zip(&parts) {
                assert!(
                    (a - b).abs() <= 1e-4 * b.abs().max(1e-2),
                    "{activation:?}: {ours:?} vs {parts:?}"
                );
            }
            assert_eq!(fast.grad().len(), burn_grad.len());
            assert!(burn_grad.iter().any(|v| *v != 0.0));
            let e = rel_err(fast.grad(), &burn_grad);
            assert!(e < 1e-4, "{activation:?}: gradient rel err {e}");
            // The actor's values agree with the burn forwards.
            let sa = burn::tensor::Tensor::cat(
                vec![
                    crate::algo::nn::tensor2(p.observations.clone(), [n, obs], &plain),
                    crate::algo::nn::tensor2(p.actions.clone(), [n, act], &plain),
                ],
                1,
            );
            let [_, q_h, q_r, _] = fast.actor_values(&p.observations, &p.actions, n);
            let burn_qh = crate::algo::nn::host(target.q_h_max(sa.clone()));
            let burn_qr = crate::algo::nn::host(target.q_r_min(sa));
            assert!(rel_err(&q_h, &burn_qh) < 1e-5 && rel_err(&q_r, &burn_qr) < 1e-5);
        }
    }
}
