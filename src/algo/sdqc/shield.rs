//! Trial (issue 28): the HJ value of the cost policy π_h itself, Q_h^{π_h}(z_h, a), fitted after
//! phase 3 by fitted-Q evaluation on the dataset — the target's next action is π_h's own
//! sample at s', not the in-support optimum the phase-2 critic assumes. The gate then takes
//! π_r's (or π_to's) sample only where π_h could still recover after it
//! (Q_h^{π_h}(z_h, a) ≤ 0), and hands over to π_h otherwise.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::RngExt;
use serde_json::{Value, json};

use super::nets::CostStack;
use crate::algo::fisor::Prepared;
use crate::algo::iql::hj_target_tensor;
use crate::algo::nn::diffusion::{SamplerNoise, VpSchedule};
use crate::algo::nn::ema;
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::nn::resnet::EpsNet;
use crate::algo::nn::sampling::sample_candidates;
use crate::algo::nn::{host, tensor2};
use crate::rng::Rng;

/// Rows per no-grad pass over the dataset.
const CHUNK: usize = 4096;

/// What the fit needs besides the dataset.
pub struct ShieldFit<'a> {
    pub cost: &'a CostStack,
    /// π_h as exported (EMA, folded), conditioned on z_h (or the observation).
    pub pi_h: &'a EpsNet,
    pub pi_h_reads_state: bool,
    pub schedule: &'a VpSchedule,
    pub noise: SamplerNoise,
    pub hidden: usize,
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub tau: f64,
    pub gamma: f64,
}

fn encode(cost: &CostStack, obs: &[f32], od: usize, dev: &Device) -> Vec<f32> {
    let mut z = Vec::with_capacity(obs.len());
    for chunk in obs.chunks(CHUNK * od.max(1)) {
        let s = tensor2(chunk.to_vec(), [chunk.len() / od, od], dev);
        z.extend(host(cost.enc.forward(s, None)));
    }
    z
}

fn gather(v: &[f32], width: usize, idx: &[usize]) -> Vec<f32> {
    idx.iter()
        .flat_map(|&i| v[i * width..(i + 1) * width].iter().copied())
        .collect()
}

/// Q rows of `net` on [z, a] for every row, in chunks.
fn q_rows(net: &Mlp, z: &[f32], zd: usize, a: &[f32], ad: usize, dev: &Device) -> Vec<f32> {
    let rows = z.len() / zd.max(1);
    let mut out = Vec::with_capacity(rows);
    let mut start = 0;
    while start < rows {
        let end = (start + CHUNK).min(rows);
        let zt = tensor2(z[start * zd..end * zd].to_vec(), [end - start, zd], dev);
        let at = tensor2(a[start * ad..end * ad].to_vec(), [end - start, ad], dev);
        out.extend(host(net.forward(Tensor::cat(vec![zt, at], 1))));
        start = end;
    }
    out
}

/// Fits Q_h^{π_h} on the plain device `plain` (gradients on `dev`). Returns the network and a
/// summary for the job result.
pub fn fit(f: &ShieldFit<'_>, p: &Prepared, g: &mut Rng, plain: &Device, dev: &Device) -> (Mlp, Value) {
    let (od, ad, n) = (p.obs_dim, p.act_dim, p.len());
    let zh = encode(f.cost, &p.observations, od, plain);
    let zh2 = encode(f.cost, &p.next_observations, od, plain);
    let zd = zh.len() / n.max(1);
    // π_h's own action at every next state, drawn once: the evaluation's fixed next actions.
    let sample_at = |z: &[f32], obs: &[f32], g: &mut Rng| {
        let mut a = Vec::with_capacity(n * ad);
        let (cond, cd) = if f.pi_h_reads_state { (obs, od) } else { (z, zd) };
        for chunk in cond.chunks(CHUNK * cd.max(1)) {
            let rows = chunk.len() / cd;
            let c = tensor2(chunk.to_vec(), [rows, cd], plain);
            a.extend(sample_candidates(f.pi_h, c, rows, ad, f.schedule, f.noise, g, plain));
        }
        a
    };
    let a2 = sample_at(&zh2, &p.next_observations, g);
    let mut q = Mlp::new(zd + ad, f.hidden, 2, 1, Activation::Mish, g, dev);
    let mut q_t = q.valid();
    let mut opt: ModuleOptimizer = AdamConfig::new().init();
    let mut last_loss = f64::NAN;
    for _ in 0..f.steps {
        let idx: Vec<usize> = (0..f.batch).map(|_| g.random_range(0..n)).collect();
        let b = idx.len();
        let za2 = Tensor::cat(
            vec![
                tensor2(gather(&zh2, zd, &idx), [b, zd], plain),
                tensor2(gather(&a2, ad, &idx), [b, ad], plain),
            ],
            1,
        );
        let col = |v: &[f32]| tensor2(idx.iter().map(|&i| v[i]).collect(), [b, 1], plain);
        let y = hj_target_tensor(col(&p.h), q_t.forward(za2), col(&p.masks), f.gamma);
        let y = Tensor::from_data(y.into_data(), dev);
        let za = Tensor::cat(
            vec![
                tensor2(gather(&zh, zd, &idx), [b, zd], dev),
                tensor2(gather(&p.actions, ad, &idx), [b, ad], dev),
            ],
            1,
        );
        let loss = (q.forward(za) - y).powi_scalar(2).mean();
        last_loss = host(loss.clone().reshape([1])).first().copied().unwrap_or(f32::NAN) as f64;
        let grads = GradientsParams::from_grads(loss.backward(), &q);
        q = opt.step(f.lr, q, grads);
        q_t = ema::update(q_t, &q.valid(), f.tau);
    }
    let q = q.valid();
    let a_own = sample_at(&zh, &p.observations, g);
    let v_own = q_rows(&q, &zh, zd, &a_own, ad, plain);
    let q_data = q_rows(&q, &zh, zd, &p.actions, ad, plain);
    let frac = |v: &[f32]| v.iter().filter(|x| **x <= 0.0).count() as f64 / v.len().max(1) as f64;
    let summary = json!({
        "steps": f.steps, "final_loss": last_loss,
        "feasible_under_pi_h": frac(&v_own), "feasible_data_action": frac(&q_data),
    });
    (q, summary)
}
