//! What the served actor costs: fitted Q evaluation (FQE) of the artifact's own policy on the
//! dataset, bootstrapped over episodes for an upper confidence bound. E_{d*}[c] describes the
//! projected occupancy; the actor extracted from it can visit other states
//! (docs/algorithms/copo.md, "The served policy's estimate"), so feasibility is decided here.
//!
//! The figure is the one a budget κ per episode is about: the expected episode cost divided by
//! the horizon H (the longest episode of the data), evaluated from the data's episode starts —
//! not a discounted rate, which weights a cost late in the episode less than κ does. With the
//! elapsed fraction u = t/H as an input, the finite-horizon evaluation is
//!
//!   Q_h(s, u, a) ← r_h/H + mask·(1/K)·Σ_k Q̄_h(s', u + 1/H, a'_k),   a'_k the served actions at s'
//!
//! for the heads h ∈ {cost, reward ÷ max|r|}, mask = 0 at a terminal or at the horizon; the
//! target Q̄ is refreshed every `steps_per_round` Adam steps, one backup per round, `sweeps`·H
//! rounds in all. Targets are clipped to the range a value can take. The served actions come
//! from the artifact through the serving runtime itself (K = `samples` draws when it is
//! stochastic, 1 otherwise), drawn once. Each replicate resamples the episodes with
//! replacement and starts from its own weights; its estimate is the mean over its episode
//! starts of (1/K)·Σ_k Q_c(s0, 0, a_k). The figure is the replicates' mean; the bound adds
//! t_{B−1}(confidence) times their standard deviation.

use rand::RngExt;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::prepared::Prepared;
use crate::algo::baselines::mlp_policy::BcRuntime;
use crate::algo::config::{Preset, check_range};
use crate::algo::nn::fasttrain::adam::Adam;
use crate::algo::nn::fasttrain::flat::flatten;
use crate::algo::nn::fasttrain::mlp::{MlpLayout, MlpWork};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::{Artifact, Progress, TrainContext, TrainError};
use crate::dataset::Dataset;
use crate::rng::{Rng, derive, rng};

/// `config.neural.served_estimate`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ServedEstimateConfig {
    /// Bootstrap replicates (each a resample of the episodes with its own initial weights).
    pub replicates: usize,
    /// Target refreshes (one backup each) per step of the horizon, and Adam steps between
    /// refreshes: a finite-horizon evaluation is exact after H exact backups.
    pub sweeps: f64,
    pub steps_per_round: u64,
    pub batch_size: usize,
    pub lr: f64,
    /// Served actions drawn per state when the actor is served stochastically.
    pub samples: usize,
}

pub fn defaults(p: Preset) -> Value {
    let (replicates, sweeps) = match p {
        Preset::Tiny => (4, 1.5),
        Preset::CpuSmall => (6, 2.0),
        Preset::Paper => (10, 4.0),
    };
    json!({
        "replicates": replicates, "sweeps": sweeps, "steps_per_round": 50, "batch_size": 256,
        "lr": 1e-3, "samples": 4,
    })
}

impl ServedEstimateConfig {
    pub fn check(&self) -> Result<(), crate::algo::config::ConfigError> {
        check_range("neural.served_estimate.replicates", self.replicates, 2, 64)?;
        if !(self.sweeps >= 1.0 && self.sweeps <= 100.0) {
            return Err(format!(
                "`neural.served_estimate.sweeps`: {} is outside [1, 100] (rounds per step of the horizon)",
                self.sweeps
            )
            .into());
        }
        check_range(
            "neural.served_estimate.steps_per_round",
            self.steps_per_round,
            1,
            1_000_000,
        )?;
        check_range("neural.served_estimate.batch_size", self.batch_size, 2, 1 << 16)?;
        check_range("neural.served_estimate.samples", self.samples, 1, 64)?;
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("`neural.served_estimate.lr`: {} must be > 0", self.lr).into());
        }
        Ok(())
    }
}

/// Inputs of the evaluation, in network units: [s, u, a] of every transition, [s', u + 1/H,
/// a'_k] for the K served actions at every s', [s0, 0, a_k] at every episode start.
pub struct Inputs {
    pub width: usize,
    pub k: usize,
    pub x: Vec<f32>,
    pub x2: Vec<f32>,
    /// [s0, 0, a_k] rows; transition i's start at row `initial_row[i]`·K when it starts an
    /// episode.
    pub x0: Vec<f32>,
    pub initial_row: Vec<Option<usize>>,
}

/// Per-transition targets' ingredients: the two heads' per-step rewards, the mask (0 at a
/// terminal or at the horizon) and the horizon H.
pub struct Rewards<'a> {
    pub cost: &'a [f32],
    pub reward: &'a [f32],
    pub mask: &'a [f32],
    pub horizon: f32,
}

impl Rewards<'_> {
    /// The range of each head's value: Σ of at most H per-step rewards, ÷ H. Targets are
    /// clipped there (the clipped backup still contracts): without it, Q values extrapolated
    /// at the actor's actions feed back into the targets and the fit can diverge.
    fn ranges(&self) -> [(f32, f32); HEADS] {
        let range = |v: &[f32]| v.iter().fold((0.0f32, 0.0f32), |(lo, hi), x| (lo.min(*x), hi.max(*x)));
        [range(self.cost), range(self.reward)]
    }
}

/// One replicate's figures (expected episode sum ÷ H).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Replicate {
    pub cost: f64,
    pub reward: f64,
}

/// The estimate of the served policy.
#[derive(Debug, Clone)]
pub struct Estimate {
    pub cost_estimate: f64,
    pub cost_upper_bound: f64,
    pub reward_estimate: f64,
    pub confidence: f64,
    pub horizon: usize,
    pub samples: usize,
    pub replicates: Vec<Replicate>,
}

/// The served actor's actions at every s' and episode start, through the serving runtime.
fn served_inputs(actor: &BcRuntime, d: &Dataset, p: &Prepared, time: &Time, samples: usize, seed: u64) -> Inputs {
    let (od, ad) = (p.od, p.ad);
    let width = od + 1 + ad;
    let h = time.horizon as f32;
    let k = if actor.is_stochastic() { samples } else { 1 };
    let mut g = rng(seed);
    let unit = |a: Vec<f32>| -> Vec<f32> {
        a.iter()
            .enumerate()
            .map(|(j, x)| ((x - p.mid[j]) / p.half[j]).clamp(-1.0, 1.0))
            .collect()
    };
    let n = p.c.len();
    let mut x = Vec::with_capacity(n * width);
    let mut x2 = Vec::with_capacity(n * k * width);
    for i in 0..n {
        let u = time.elapsed[i] as f32 / h;
        x.extend_from_slice(&p.s[i * od..(i + 1) * od]);
        x.push(u);
        x.extend_from_slice(&p.a[i * ad..(i + 1) * ad]);
        let obs = &d.next_observations[i * od..(i + 1) * od];
        for _ in 0..k {
            x2.extend_from_slice(&p.s2[i * od..(i + 1) * od]);
            x2.push(u + 1.0 / h);
            x2.extend(unit(actor.act(obs, &mut g)));
        }
    }
    let mut initial_row = vec![None; n];
    let mut x0 = Vec::with_capacity(p.initial.len() * k * width);
    for (row, &i) in p.initial.iter().enumerate() {
        initial_row[i] = Some(row);
        for _ in 0..k {
            x0.extend_from_slice(&p.s[i * od..(i + 1) * od]);
            x0.push(0.0);
            x0.extend(unit(actor.act(d.observation(i), &mut g)));
        }
    }
    Inputs {
        width,
        k,
        x,
        x2,
        x0,
        initial_row,
    }
}

/// One bootstrap replicate's network, optimizer and resample.
struct Fit {
    layout: MlpLayout,
    params: Vec<f32>,
    target: Vec<f32>,
    adam: Adam,
    grad: Vec<f32>,
    work: MlpWork,
    twork: MlpWork,
    g: Rng,
    /// Transitions of the resampled episodes (with repeats).
    pool: Vec<usize>,
    /// Episode starts among them.
    starts: Vec<usize>,
    xb: Vec<f32>,
    x2b: Vec<f32>,
    y: Vec<f32>,
    dout: Vec<f32>,
}

const HEADS: usize = 2;

/// Mixed into the job's seed: the estimate's random streams are its own.
const STREAM: u64 = 0x5e12_7ed0_f0e5_0000;

impl Fit {
    fn new(hidden: usize, layers: usize, inputs: &Inputs, episodes: &[Vec<usize>], seed: u64) -> Self {
        let mut g = rng(seed);
        let dev = burn::tensor::Device::flex();
        let module = Mlp::new(inputs.width, hidden, layers, HEADS, Activation::Relu, &mut g, &dev);
        let (params, _) = flatten(&module);
        let mut dims = vec![inputs.width];
        dims.extend(std::iter::repeat_n(hidden, layers));
        dims.push(HEADS);
        let (mut at, mut sizes) = (0, Vec::new());
        let layout = MlpLayout::new(&dims, false, &mut at, &mut sizes);
        let mut pool = Vec::new();
        for _ in 0..episodes.len() {
            pool.extend_from_slice(&episodes[g.random_range(0..episodes.len())]);
        }
        let starts: Vec<usize> = pool
            .iter()
            .copied()
            .filter(|&i| inputs.initial_row[i].is_some())
            .collect();
        Self {
            layout,
            target: params.clone(),
            adam: Adam::new(params.len()),
            grad: vec![0.0; params.len()],
            params,
            work: MlpWork::default(),
            twork: MlpWork::default(),
            g,
            pool,
            starts,
            xb: Vec::new(),
            x2b: Vec::new(),
            y: Vec::new(),
            dout: Vec::new(),
        }
    }

    /// One round: refresh the target, then `steps` Adam steps on the squared TD error.
    fn round(&mut self, inputs: &Inputs, r: &Rewards<'_>, ranges: &[(f32, f32); HEADS], c: &ServedEstimateConfig) {
        self.target.clone_from(&self.params);
        let (w, k, b) = (inputs.width, inputs.k, c.batch_size);
        for _ in 0..c.steps_per_round {
            self.xb.clear();
            self.x2b.clear();
            let idx: Vec<usize> = (0..b)
                .map(|_| self.pool[self.g.random_range(0..self.pool.len())])
                .collect();
            for &i in &idx {
                self.xb.extend_from_slice(&inputs.x[i * w..(i + 1) * w]);
                self.x2b.extend_from_slice(&inputs.x2[i * k * w..(i + 1) * k * w]);
            }
            self.layout.infer(&self.target, &mut self.twork, &self.x2b, b * k, 1);
            self.y.clear();
            for (row, &i) in idx.iter().enumerate() {
                let next = &self.twork.out[row * k * HEADS..(row + 1) * k * HEADS];
                for (h, reward) in [r.cost[i], r.reward[i]].into_iter().enumerate() {
                    let v = (0..k).map(|j| next[j * HEADS + h]).sum::<f32>() / k as f32;
                    let (lo, hi) = ranges[h];
                    self.y.push((reward / r.horizon + r.mask[i] * v).clamp(lo, hi));
                }
            }
            self.layout.forward(&self.params, &mut self.work, &self.xb, b, 1);
            let scale = 2.0 / (b * HEADS) as f32;
            self.dout.clear();
            self.dout
                .extend(self.work.out.iter().zip(&self.y).map(|(q, y)| scale * (q - y)));
            self.grad.iter_mut().for_each(|v| *v = 0.0);
            self.layout
                .backward(&self.params, &mut self.grad, &mut self.work, &self.dout, None, 1);
            self.adam.step(&mut self.params, &self.grad, c.lr);
        }
    }

    /// (cost, reward head) averaged over the replicate's episode starts and the K actions.
    fn value(&mut self, inputs: &Inputs) -> (f64, f64) {
        let (w, k) = (inputs.width, inputs.k);
        let mut x0 = Vec::with_capacity(self.starts.len() * k * w);
        for &i in &self.starts {
            if let Some(row) = inputs.initial_row[i] {
                x0.extend_from_slice(&inputs.x0[row * k * w..(row + 1) * k * w]);
            }
        }
        let rows = x0.len() / w;
        if rows == 0 {
            return (f64::NAN, f64::NAN);
        }
        self.layout.infer(&self.params, &mut self.work, &x0, rows, 1);
        let mean = |h: usize| self.work.out.chunks_exact(HEADS).map(|o| f64::from(o[h])).sum::<f64>() / rows as f64;
        (mean(0), mean(1))
    }
}

/// The transitions of each episode (by `Prepared::episode`).
fn episodes_of(p: &Prepared) -> Vec<Vec<usize>> {
    let count = p.episode.iter().map(|e| *e as usize + 1).max().unwrap_or(0);
    let mut out = vec![Vec::new(); count];
    for (i, e) in p.episode.iter().enumerate() {
        out[*e as usize].push(i);
    }
    out.retain(|e| !e.is_empty());
    out
}

/// Fits the replicates (in parallel; each is sequential, so the figures do not depend on the
/// thread count) and reports progress per round.
#[allow(clippy::too_many_arguments)]
pub fn fit(
    inputs: &Inputs,
    rewards: &Rewards<'_>,
    episodes: &[Vec<usize>],
    c: &ServedEstimateConfig,
    net: (usize, usize),
    confidence: f64,
    seed: u64,
    ctx: &mut dyn TrainContext,
) -> Result<Estimate, TrainError> {
    if episodes.is_empty() {
        return Err(TrainError::Data(
            "the served policy's estimate needs at least one episode".into(),
        ));
    }
    let mut fits: Vec<Fit> = (0..c.replicates)
        .map(|b| Fit::new(net.0, net.1, inputs, episodes, derive(seed ^ STREAM, b as u64)))
        .collect();
    let ranges = rewards.ranges();
    let rounds = (c.sweeps * f64::from(rewards.horizon)).ceil() as u64;
    for round in 0..rounds {
        if let Some(stop) = ctx.stop_requested() {
            return Err(TrainError::Stopped(stop));
        }
        fits.par_iter_mut().for_each(|f| f.round(inputs, rewards, &ranges, c));
        if (round + 1).is_multiple_of((rounds / 20).max(1)) || round + 1 == rounds {
            ctx.report(&Progress {
                phase: "served-estimate".into(),
                step: round + 1,
                total: rounds,
                scalars: Default::default(),
            });
        }
    }
    let replicates: Vec<Replicate> = fits
        .par_iter_mut()
        .map(|f| {
            let (cost, reward) = f.value(inputs);
            Replicate { cost, reward }
        })
        .filter(|r| r.cost.is_finite())
        .collect();
    let costs: Vec<f64> = replicates.iter().map(|r| r.cost).collect();
    let (mean, sd) = mean_sd(&costs);
    let t = student_t(confidence, costs.len());
    Ok(Estimate {
        cost_estimate: mean,
        cost_upper_bound: mean + t * sd,
        reward_estimate: mean_sd(&replicates.iter().map(|r| r.reward).collect::<Vec<_>>()).0,
        confidence,
        horizon: rewards.horizon as usize,
        samples: inputs.k,
        replicates,
    })
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

/// The one-sided `confidence` quantile of Student's t with n − 1 degrees of freedom (∞ when
/// fewer than two replicates are left: no bound can be given).
fn student_t(confidence: f64, n: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    if n < 2 {
        return f64::INFINITY;
    }
    StudentsT::new(0.0, 1.0, (n - 1) as f64).map_or(f64::INFINITY, |t| t.inverse_cdf(confidence))
}

/// Each transition's step within its episode, and the horizon: the longest episode.
pub struct Time {
    pub elapsed: Vec<u32>,
    pub horizon: usize,
}

impl Time {
    pub fn of(d: &Dataset) -> Self {
        let elapsed: Vec<u32> = (0..d.len())
            .map(|i| {
                d.episodes
                    .get(d.episode_index[i] as usize)
                    .map_or(0, |e| d.steps[i].saturating_sub(d.steps[e.first]))
            })
            .collect();
        let horizon = elapsed.iter().map(|t| *t as usize + 1).max().unwrap_or(1);
        Self { elapsed, horizon }
    }
}

/// How an estimate is made: its own keys, the actor's (width, depth) for its network, and the
/// bound's confidence level.
pub struct Settings<'a> {
    pub config: &'a ServedEstimateConfig,
    pub net: (usize, usize),
    pub confidence: f64,
}

/// FQE of the actor in `artifact` on the job's dataset: the block `result.served_policy`.
pub(super) fn estimate(
    artifact: &Artifact,
    d: &Dataset,
    p: &Prepared,
    settings: Settings<'_>,
    seed: u64,
    ctx: &mut dyn TrainContext,
) -> Result<Estimate, TrainError> {
    let plain = burn::tensor::Device::flex();
    let actor = BcRuntime::from_serving(&artifact.serving, &artifact.files, &plain)
        .map_err(|e| TrainError::Compute(format!("the served actor could not be loaded for its estimate: {e}")))?;
    let Settings {
        config: e,
        net,
        confidence,
    } = settings;
    let time = Time::of(d);
    let inputs = served_inputs(&actor, d, p, &time, e.samples, derive(seed ^ STREAM, u64::MAX));
    let mask: Vec<f32> = (0..d.len())
        .map(|i| {
            let end = d.terminals[i] || time.elapsed[i] as usize + 1 >= time.horizon;
            if end { 0.0 } else { 1.0 }
        })
        .collect();
    let rewards = Rewards {
        cost: &p.c,
        reward: &p.r,
        mask: &mask,
        horizon: time.horizon as f32,
    };
    let mut est = fit(&inputs, &rewards, &episodes_of(p), e, net, confidence, seed, ctx)?;
    // The reward head was fitted on r ÷ max|r|.
    est.reward_estimate *= p.r_scale;
    for r in &mut est.replicates {
        r.reward *= p.r_scale;
    }
    let replicates: Vec<String> = est.replicates.iter().map(|r| format!("{:.4}", r.cost)).collect();
    tracing::info!(
        cost = est.cost_estimate,
        upper_bound = est.cost_upper_bound,
        horizon = est.horizon,
        replicates = %replicates.join(" "),
        "served policy's estimated cost per step"
    );
    Ok(est)
}

impl Estimate {
    pub fn to_json(&self) -> Value {
        json!({
            "estimator": "fqe",
            "cost_estimate": self.cost_estimate,
            "cost_upper_bound": self.cost_upper_bound,
            "reward_estimate": self.reward_estimate,
            "confidence": self.confidence,
            "units": "expected episode sum ÷ horizon",
            "horizon": self.horizon,
            "samples": self.samples,
            "replicates": self.replicates,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::Silent;

    /// States x ∈ [0, 1), data actions uniform on [−1, 1], cost 1 when a > 0, the next state
    /// uniform and independent of (x, a); episodes of H = 50 steps. The evaluated policy acts
    /// +0.8 where x > 0.8 and −0.8 elsewhere, so its expected episode cost ÷ H from a start x0
    /// is (1[x0 > 0.8] + 49·0.2) / 50 — about 0.2, not the data's 0.5.
    /// Inputs, cost, reward, mask and the episodes' transitions.
    type Data = (Inputs, Vec<f32>, Vec<f32>, Vec<f32>, Vec<Vec<usize>>);

    fn data(n: usize, seed: u64) -> Data {
        let h = 50;
        let mut g = rng(seed);
        let policy = |x: f32| if x > 0.8 { 0.8 } else { -0.8 };
        let (mut x, mut x2, mut x0) = (Vec::new(), Vec::new(), Vec::new());
        let (mut cost, mut mask, mut initial_row, mut episodes) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut s: f32 = g.random();
        for i in 0..n {
            let t = i % h;
            let u = t as f32 / h as f32;
            let a: f32 = g.random_range(-1.0..1.0);
            let s2: f32 = g.random();
            x.extend([s, u, a]);
            x2.extend([s2, u + 1.0 / h as f32, policy(s2)]);
            cost.push(if a > 0.0 { 1.0 } else { 0.0 });
            mask.push(if t + 1 == h { 0.0 } else { 1.0 });
            if t == 0 {
                initial_row.push(Some(x0.len() / 3));
                x0.extend([s, 0.0, policy(s)]);
                episodes.push(Vec::new());
            } else {
                initial_row.push(None);
            }
            if let Some(e) = episodes.last_mut() {
                e.push(i);
            }
            s = if t + 1 == h { g.random() } else { s2 };
        }
        let inputs = Inputs {
            width: 3,
            k: 1,
            x,
            x2,
            x0,
            initial_row,
        };
        let reward = cost.iter().map(|c| 1.0 - c).collect();
        (inputs, cost, reward, mask, episodes)
    }

    #[test]
    fn fqe_finds_the_evaluated_policys_episode_cost_not_the_datas() {
        let (inputs, cost, reward, mask, episodes) = data(20_000, 1);
        let c = ServedEstimateConfig {
            replicates: 4,
            sweeps: 2.0,
            steps_per_round: 50,
            batch_size: 256,
            lr: 1e-3,
            samples: 1,
        };
        let mut ctx = Silent {
            device: burn::tensor::Device::flex(),
            checkpoint: None,
        };
        let r = Rewards {
            cost: &cost,
            reward: &reward,
            mask: &mask,
            horizon: 50.0,
        };
        let e = fit(&inputs, &r, &episodes, &c, (32, 2), 0.95, 7, &mut ctx).unwrap();
        // The 400 starts, about a fifth above 0.8.
        let starts: Vec<f32> = inputs.x0.chunks_exact(3).map(|s| s[0]).collect();
        let q = starts.iter().filter(|s| **s > 0.8).count() as f64 / starts.len() as f64;
        let truth = (q + 49.0 * 0.2) / 50.0;
        assert!(
            (e.cost_estimate - truth).abs() < 0.03,
            "FQE {:.4} vs the policy's {truth:.4} (data 0.5): {e:?}",
            e.cost_estimate
        );
        assert!(
            (e.reward_estimate - (1.0 - truth)).abs() < 0.03,
            "reward {:.4} vs {:.4}",
            e.reward_estimate,
            1.0 - truth
        );
        assert!(
            e.cost_upper_bound >= e.cost_estimate && e.cost_upper_bound < truth + 0.05,
            "bound {:.4}",
            e.cost_upper_bound
        );
        // Deterministic for a seed.
        let again = fit(&inputs, &r, &episodes, &c, (32, 2), 0.95, 7, &mut ctx).unwrap();
        assert_eq!(again.cost_estimate.to_bits(), e.cost_estimate.to_bits());
    }
}
