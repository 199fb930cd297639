//! The transitions of a continuous dataset in network units, minibatches drawn from them,
//! the data's discounted to-go sums, and the cadence of progress and checkpoints the neural
//! stages share.

use std::collections::BTreeMap;

use burn::tensor::{Device, Tensor};
use rand::RngExt;
use serde_json::{Value, json};

use crate::algo::baselines::bc::{Encoding, encoding_for};
use crate::algo::nn::{normal, tensor2};
use crate::algo::stats::correlation;
use crate::algo::{Progress, TrainContext, TrainError};
use crate::dataset::{Dataset, Space};
use crate::rng::Rng;

/// The transitions in network units.
pub(super) struct Prepared {
    pub od: usize,
    pub ad: usize,
    pub enc: Encoding,
    pub s: Vec<f32>,
    pub a: Vec<f32>,
    /// Rewards divided by max |r| (stage A's scale; the projection never reads them).
    pub r: Vec<f32>,
    /// max |r| of the data (1 when every reward is 0).
    pub r_scale: f64,
    pub c: Vec<f32>,
    pub s2: Vec<f32>,
    pub mask: Vec<f32>,
    pub initial: Vec<usize>,
    pub mid: Vec<f32>,
    pub half: Vec<f32>,
    /// w_R(s, a) per transition (Algorithm 1 stage B); None = w_R ≡ 1.
    pub w_r: Option<Vec<f32>>,
    /// Each transition's position in its episode, (step − first) / length ∈ [0, 1): where in the
    /// episodes d* puts its mass (a reweighting of states no action change can realize shows here).
    pub progress: Vec<f32>,
    /// The cost per step of each transition's episode: whether d* lowers its cost by reweighting
    /// whole episodes (which a Markov policy realizes only if states reveal the episode's style).
    pub episode_cost_rate: Vec<f32>,
    /// The transitions ordered by (episode, step) — episodes may interleave in the file: the
    /// data's discounted cost-to-go, against which Q_c and d* are checked for carrying the cost
    /// backward, runs along it.
    pub order: Vec<u32>,
    /// Each transition's episode (into `Dataset::episodes`).
    pub episode: Vec<u32>,
}

pub(super) fn prepare(d: &Dataset) -> Result<Prepared, TrainError> {
    let (Space::Box { .. }, Space::Box { low, high }) = (&d.observation_space, &d.action_space) else {
        return Err(TrainError::Data(
            "neural COPO needs box observation and action spaces".into(),
        ));
    };
    let (mid, half): (Vec<f32>, Vec<f32>) = low
        .iter()
        .zip(high)
        .enumerate()
        .map(|(k, (l, h))| {
            if l.is_finite() && h.is_finite() && h > l {
                Ok((((l + h) / 2.0) as f32, ((h - l) / 2.0) as f32))
            } else {
                Err(TrainError::Data(format!(
                    "action dimension {k}: bounds [{l}, {h}] must be finite (the actor squashes into the box)"
                )))
            }
        })
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .unzip();
    let all: Vec<usize> = (0..d.len()).collect();
    let enc = encoding_for(d, &all);
    let (od, ad) = (d.obs_dim(), mid.len());
    let r_scale = d.rewards.iter().fold(0.0f32, |m, r| m.max(r.abs()));
    let r_scale = if r_scale > 0.0 { r_scale } else { 1.0 };
    let mut p = Prepared {
        od,
        ad,
        s: Vec::with_capacity(d.len() * od),
        a: Vec::with_capacity(d.len() * ad),
        r: d.rewards.iter().map(|r| r / r_scale).collect(),
        r_scale: f64::from(r_scale),
        c: d.costs.clone(),
        s2: Vec::with_capacity(d.len() * od),
        mask: d.terminals.iter().map(|t| if *t { 0.0 } else { 1.0 }).collect(),
        initial: (0..d.len()).filter(|&i| d.initial[i]).collect(),
        enc,
        mid,
        half,
        w_r: None,
        progress: Vec::with_capacity(d.len()),
        episode_cost_rate: Vec::with_capacity(d.len()),
        order: d.by_episode_and_step(),
        episode: d.episode_index.clone(),
    };
    for i in 0..d.len() {
        let (prog, rate) = d.episodes.get(d.episode_index[i] as usize).map_or((0.0, 0.0), |e| {
            let len = e.len.max(1);
            // By step, not file position: `first` is the episode's lowest step.
            let into = d.steps[i].saturating_sub(d.steps[e.first]);
            (into as f32 / len as f32, (e.cost / len as f64) as f32)
        });
        p.progress.push(prog);
        p.episode_cost_rate.push(rate);
        p.enc.encode(d.observation(i), &mut p.s);
        p.enc.encode(&d.next_observations[i * od..(i + 1) * od], &mut p.s2);
        for (k, x) in d.action(i).iter().enumerate() {
            p.a.push(((x - p.mid[k]) / p.half[k]).clamp(-1.0, 1.0));
        }
    }
    if p.initial.is_empty() {
        p.initial.push(0);
    }
    Ok(p)
}

/// The data's discounted cost-to-go Σ_t γ^t c_t from each transition to its episode's end
/// (or its terminal transition).
pub(super) fn cost_to_go(p: &Prepared, gamma: f64) -> Vec<f64> {
    discounted_to_go(p, gamma, |i| f64::from(p.c[i]))
}

/// Σ_t γ^t x(t) from each transition to its episode's end (or its terminal transition),
/// computed backward along `order`.
pub(super) fn discounted_to_go(p: &Prepared, gamma: f64, x: impl Fn(usize) -> f64) -> Vec<f64> {
    let mut g = vec![0.0; p.c.len()];
    for (k, &i) in p.order.iter().enumerate().rev() {
        let i = i as usize;
        let next = p.order.get(k + 1).map(|&j| j as usize);
        let after = match next {
            Some(j) if p.episode[j] == p.episode[i] && p.mask[i] > 0.0 => gamma * g[j],
            _ => 0.0,
        };
        g[i] = x(i) + after;
    }
    g
}

/// Where d* (per-transition weights `ws` = d*/d^D) puts its mass against the data: its mean
/// position within episodes, the cost rate of the episodes it weights, and whether it carries
/// the cost backward (a d* that avoids costs must weight the approaches to them less, not only
/// the costly transitions): the data's discounted cost-to-go G under d^D and d*, its reduction
/// next to the per-step cost's, and — for the dual — how Q_c(s, a) follows G (Q_c ≈ −λ·G + a
/// potential; a correlation near 0 means the Bellman-flow term did not learn).
pub(super) fn mass_figures(p: &Prepared, gamma: f64, ws: &[f64], cost: f64, q_c: Option<&[f64]>) -> Value {
    let n = p.c.len().max(1) as f64;
    let wsum = ws.iter().sum::<f64>().max(1e-12);
    let mean = |x: &[f32]| x.iter().map(|v| f64::from(*v)).sum::<f64>() / n;
    let weighted = |x: &[f32]| ws.iter().zip(x).map(|(w, v)| w * f64::from(*v)).sum::<f64>() / wsum;
    let data_cost = mean(&p.c);
    let g = cost_to_go(p, gamma);
    let g_data = g.iter().sum::<f64>() / n;
    let g_star = g.iter().zip(ws).map(|(g, w)| g * w).sum::<f64>() / wsum;
    let rel = |a: f64, b: f64| (b > 0.0).then(|| 1.0 - a / b);
    let mut carried = json!({
        "gamma": gamma,
        "data": g_data,
        "d_star": g_star,
        "reduction": rel(g_star, g_data),
        "cost_reduction": rel(cost, data_cost),
    });
    if let Some(qs) = q_c {
        let qm = qs.iter().sum::<f64>() / qs.len().max(1) as f64;
        let q_std = (qs.iter().map(|q| (q - qm) * (q - qm)).sum::<f64>() / qs.len().max(1) as f64).sqrt();
        carried["q_c_correlation"] = json!(correlation(qs, &g));
        carried["q_c_std"] = json!(q_std);
    }
    json!({
        "data_cost": data_cost,
        "episode_progress": {"data": mean(&p.progress), "d_star": weighted(&p.progress)},
        "episode_cost_rate": {"data": data_cost, "d_star": weighted(&p.episode_cost_rate)},
        "cost_to_go": carried,
    })
}

pub(super) struct Batch {
    pub s: Tensor<2>,
    pub a: Tensor<2>,
    pub r: Tensor<2>,
    pub c: Tensor<2>,
    /// w_R of each sample (None when w_R ≡ 1).
    pub w: Option<Tensor<2>>,
    /// The same weights on the host (for the per-sample d*/d^D without a read-back).
    pub w_host: Option<Vec<f32>>,
    pub s2: Tensor<2>,
    pub mask: Tensor<2>,
    pub s0: Tensor<2>,
    pub eps2: Tensor<2>,
    pub eps0: Tensor<2>,
    /// The transitions drawn.
    pub idx: Vec<usize>,
}

pub(super) fn draw(p: &Prepared, n: usize, g: &mut Rng, dev: &Device) -> Batch {
    let (od, ad) = (p.od, p.ad);
    let (mut s, mut a, mut r, mut c, mut w, mut s2, mut m, mut s0) = (
        Vec::with_capacity(n * od),
        Vec::with_capacity(n * ad),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n * od),
        Vec::with_capacity(n),
        Vec::with_capacity(n * od),
    );
    let mut idx = Vec::with_capacity(n);
    for _ in 0..n {
        let i = g.random_range(0..p.c.len());
        idx.push(i);
        s.extend_from_slice(&p.s[i * od..(i + 1) * od]);
        a.extend_from_slice(&p.a[i * ad..(i + 1) * ad]);
        r.push(p.r[i]);
        c.push(p.c[i]);
        if let Some(wr) = &p.w_r {
            w.push(wr[i]);
        }
        s2.extend_from_slice(&p.s2[i * od..(i + 1) * od]);
        m.push(p.mask[i]);
        let j = p.initial[g.random_range(0..p.initial.len())];
        s0.extend_from_slice(&p.s[j * od..(j + 1) * od]);
    }
    Batch {
        s: tensor2(s, [n, od], dev),
        a: tensor2(a, [n, ad], dev),
        r: tensor2(r, [n, 1], dev),
        c: tensor2(c, [n, 1], dev),
        w: p.w_r.is_some().then(|| tensor2(w.clone(), [n, 1], dev)),
        w_host: p.w_r.is_some().then_some(w),
        s2: tensor2(s2, [n, od], dev),
        mask: tensor2(m, [n, 1], dev),
        s0: tensor2(s0, [n, od], dev),
        eps2: tensor2(normal(n * ad, g), [n, ad], dev),
        eps0: tensor2(normal(n * ad, g), [n, ad], dev),
        idx,
    }
}

/// The cadence the neural stages share: progress every 100 steps and at the end, a checkpoint
/// at every fifth of the run (the final one is the caller's).
pub(super) fn cadence(
    ctx: &mut dyn TrainContext,
    phase: &str,
    step: u64,
    total: u64,
    scalars: &BTreeMap<String, f64>,
    encode: impl FnOnce() -> Result<Vec<u8>, TrainError>,
) -> Result<(), TrainError> {
    if step.is_multiple_of(100) || step == total {
        ctx.report(&Progress {
            phase: phase.into(),
            step,
            total,
            scalars: scalars.clone(),
        });
    }
    if step.is_multiple_of((total / 5).max(1)) && step < total {
        ctx.save_checkpoint(phase, step, encode()?, false)?;
    }
    Ok(())
}
