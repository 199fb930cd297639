//! A discounted cost-to-go critic for π_h's weights inside the unsafe set (trial key
//! `phase3.cost_to_go`). There the HJ target is flat — every action's target is h — so
//! Q_h − V_h^low ranks no action; the cost-to-go Q_c(s, a) = (1 − γ)c + γ·V_c(s') does: an
//! action that leaves the unsafe set sooner accrues less cost. V_c is the lower expectile of
//! Q_c over the data's actions (in-support, as V_h^low is of Q_h), so A_c = Q_c − V_c near 0
//! marks an action as good as the best the data took from that state.
//!
//! Trained on flat f32 MLPs for both training engines: it only shapes phase 3's weights and
//! is not part of the artifact.

use rand::RngExt;

use crate::algo::fisor::Prepared;
use crate::algo::nn::fasttrain::adam::Adam;
use crate::algo::nn::fasttrain::flat::flatten;
use crate::algo::nn::fasttrain::mlp::{MlpLayout, MlpWork};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::rng::{Rng, rng};

/// What the fit needs (phase 2's sizes and the run's γ, τ and expectile).
#[derive(Debug, Clone, Copy)]
pub struct Hyper {
    pub steps: u64,
    pub batch: usize,
    pub hidden: usize,
    pub lr: f64,
    pub gamma: f64,
    pub expectile: f64,
    pub tau: f64,
}

/// Mixed into the job's seed: the critic's draws are its own, so turning it on leaves every
/// other network's draws unchanged.
const STREAM: u64 = 0xc057_0060_0000_0001;

struct Net {
    layout: MlpLayout,
    p: Vec<f32>,
    adam: Adam,
    grad: Vec<f32>,
    work: MlpWork,
}

impl Net {
    fn new(input: usize, hidden: usize, g: &mut Rng) -> Self {
        let module = Mlp::new(input, hidden, 2, 1, Activation::Relu, g, &burn::tensor::Device::flex());
        let (p, _) = flatten(&module);
        let (mut at, mut sizes) = (0, Vec::new());
        let layout = MlpLayout::new(&[input, hidden, hidden, 1], false, &mut at, &mut sizes);
        Self {
            layout,
            adam: Adam::new(p.len()),
            grad: vec![0.0; p.len()],
            p,
            work: MlpWork::default(),
        }
    }

    /// One Adam step on the loss whose gradient with respect to the outputs of the last
    /// `forward` is `dout`.
    fn step(&mut self, dout: &[f32], lr: f64) {
        self.grad.iter_mut().for_each(|v| *v = 0.0);
        self.layout
            .backward(&self.p, &mut self.grad, &mut self.work, dout, None, 1);
        self.adam.step(&mut self.p, &self.grad, lr);
    }
}

/// The cost indicator of each transition (h > 0 where c > 0).
fn costs(p: &Prepared) -> Vec<f32> {
    p.h.iter().map(|&h| f32::from(u8::from(h > 0.0))).collect()
}

fn sa_rows(p: &Prepared, idx: &[usize], out: &mut Vec<f32>) {
    let (od, ad) = (p.obs_dim, p.act_dim);
    out.clear();
    for &i in idx {
        out.extend_from_slice(&p.observations[i * od..(i + 1) * od]);
        out.extend_from_slice(&p.actions[i * ad..(i + 1) * ad]);
    }
}

fn rows(x: &[f32], w: usize, idx: &[usize], out: &mut Vec<f32>) {
    out.clear();
    for &i in idx {
        out.extend_from_slice(&x[i * w..(i + 1) * w]);
    }
}

/// A_c = Q_c(s, a) − V_c(s) of every dataset transition, divided by its spread over the
/// dataset (so `cost_to_go` is in units of that spread whatever the data's cost density).
pub fn advantages(p: &Prepared, hp: &Hyper, seed: u64) -> Vec<f32> {
    let (od, ad, n) = (p.obs_dim, p.act_dim, p.masks.len());
    let mut g = rng(seed ^ STREAM);
    let mut q = Net::new(od + ad, hp.hidden, &mut g);
    let mut v = Net::new(od, hp.hidden, &mut g);
    let mut q_target = q.p.clone();
    let c = costs(p);
    let (b, gamma, tau) = (hp.batch.max(1), hp.gamma as f32, hp.tau as f32);
    let (e, scale) = (hp.expectile as f32, 2.0 / hp.batch.max(1) as f32);
    let (mut sa, mut s, mut s2, mut dout) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut tw = MlpWork::default();
    for _ in 0..hp.steps {
        let idx: Vec<usize> = (0..b).map(|_| g.random_range(0..n)).collect();
        sa_rows(p, &idx, &mut sa);
        rows(&p.observations, od, &idx, &mut s);
        rows(&p.next_observations, od, &idx, &mut s2);
        // V_c: the lower expectile of the target Q_c (weight `e` where Q̄ < V).
        q.layout.infer(&q_target, &mut tw, &sa, b, 1);
        let qbar = std::mem::take(&mut tw.out);
        v.layout.forward(&v.p, &mut v.work, &s, b, 1);
        dout.clear();
        dout.extend(v.work.out.iter().zip(&qbar).map(|(&vv, &qq)| {
            let u = qq - vv;
            let w = if u < 0.0 { e } else { 1.0 - e };
            -scale * w * u
        }));
        v.step(&dout, hp.lr);
        tw.out = qbar;
        // Q_c: (1 − γ)c + γ·mask·V_c(s').
        v.layout.infer(&v.p, &mut tw, &s2, b, 1);
        let y: Vec<f32> = idx
            .iter()
            .zip(&tw.out)
            .map(|(&i, &vn)| (1.0 - gamma) * c[i] + gamma * p.masks[i] * vn)
            .collect();
        q.layout.forward(&q.p, &mut q.work, &sa, b, 1);
        dout.clear();
        dout.extend(q.work.out.iter().zip(&y).map(|(&qq, &yy)| scale * (qq - yy)));
        q.step(&dout, hp.lr);
        for (t, &o) in q_target.iter_mut().zip(&q.p) {
            *t += tau * (o - *t);
        }
    }
    evaluate(p, &q_target, &q.layout, &v, n)
}

/// Standardized A_c over all `n` transitions, in chunks.
fn evaluate(p: &Prepared, q_p: &[f32], q_layout: &MlpLayout, v: &Net, n: usize) -> Vec<f32> {
    let od = p.obs_dim;
    let (mut sa, mut s, mut w) = (Vec::new(), Vec::new(), MlpWork::default());
    let mut a = Vec::with_capacity(n);
    let all: Vec<usize> = (0..n).collect();
    for idx in all.chunks(4096) {
        sa_rows(p, idx, &mut sa);
        rows(&p.observations, od, idx, &mut s);
        q_layout.infer(q_p, &mut w, &sa, idx.len(), 1);
        let qv = std::mem::take(&mut w.out);
        v.layout.infer(&v.p, &mut w, &s, idx.len(), 1);
        a.extend(qv.iter().zip(&w.out).map(|(q, v)| q - v));
    }
    let mean = a.iter().map(|&x| f64::from(x)).sum::<f64>() / n.max(1) as f64;
    let var = a.iter().map(|&x| (f64::from(x) - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
    let sd = var.sqrt().max(1e-6) as f32;
    a.iter_mut().for_each(|x| *x /= sd);
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A line, x' = x + 0.1·a with a = ±1 drawn uniformly, costly beyond x = 1, episodes of
    /// 40 steps from x₀ ∈ [0.6, 1.6]: inside the costly region stepping back (a = −1) leaves it
    /// sooner, so its cost-to-go is lower there and its advantage must rank below a = +1's.
    fn line(n_episodes: usize, seed: u64) -> Prepared {
        let mut g = rng(seed);
        let (mut s, mut s2, mut a, mut h, mut masks) = (vec![], vec![], vec![], vec![], vec![]);
        for _ in 0..n_episodes {
            let mut x: f32 = g.random_range(0.6..1.6);
            for t in 0..40 {
                let act: f32 = if g.random::<bool>() { 1.0 } else { -1.0 };
                let next = x + 0.1 * act;
                s.push(x);
                a.push(act);
                s2.push(next);
                h.push(if x > 1.0 { 25.0 } else { -1.0 });
                masks.push(if t == 39 { 0.0 } else { 1.0 });
                x = next;
            }
        }
        Prepared {
            obs_dim: 1,
            act_dim: 1,
            rewards: vec![0.0; s.len()],
            observations: s,
            next_observations: s2,
            actions: a,
            h,
            masks,
            action_mid: vec![0.0],
            action_half: vec![1.0],
            reward_scale: 1.0,
        }
    }

    #[test]
    fn stepping_out_of_the_costly_region_has_the_lower_advantage() {
        let p = line(100, 3);
        let hp = Hyper {
            steps: 3_000,
            batch: 256,
            hidden: 32,
            lr: 1e-3,
            gamma: 0.9,
            expectile: 0.9,
            tau: 0.01,
        };
        let adv = advantages(&p, &hp, 11);
        let mean = |pred: &dyn Fn(usize) -> bool| {
            let v: Vec<f32> = (0..adv.len()).filter(|&i| pred(i)).map(|i| adv[i]).collect();
            v.iter().sum::<f32>() / v.len().max(1) as f32
        };
        let inside = |i: usize| p.observations[i] > 1.05 && p.observations[i] < 1.4;
        let back = mean(&|i| inside(i) && p.actions[i] < 0.0);
        let out = mean(&|i| inside(i) && p.actions[i] > 0.0);
        // The exact gap: one step deeper costs about γ^k more at the far end; in spread units
        // it is well above the fit's noise.
        assert!(back + 0.5 < out, "A_c stepping back {back:.3} vs stepping out {out:.3}");
        // Far inside the safe region both actions cost nothing for many steps.
        let safe_back = mean(&|i| p.observations[i] < 0.5 && p.actions[i] < 0.0);
        let safe_out = mean(&|i| p.observations[i] < 0.5 && p.actions[i] > 0.0);
        assert!(
            (safe_back - safe_out).abs() < (out - back),
            "safe {safe_back:.3} / {safe_out:.3}"
        );
    }
}
