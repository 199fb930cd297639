//! Critic calibration: a trained critic's values on the dataset's own states against the
//! Monte-Carlo returns of the behaviour that recorded them.
//!
//! The HJ return is recursed backward along each recorded episode with the trainers' own target
//! (`iql::hj_target`), so a critic that learned its Bellman target reproduces it on the
//! behaviour's actions (Q_h) and brackets it by state (V_h^low below, V_h^up above — the lower
//! and upper expectiles over in-support actions). A V_h^low above 0 on a state from which the
//! behaviour itself stayed feasible is wrong whatever the other actions do: that is the
//! "infeasible everywhere" failure this block exists to show. See
//! `docs/algorithms/sdqc.md#critic-calibration`.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::algo::iql::hj_target;
use crate::algo::stats::rank_correlation;
use crate::dataset::Dataset;

/// Bins of equal state counts, by the behaviour's return.
pub const BINS: usize = 10;

/// A V_h^low that calls more than this share of the behaviour-feasible states infeasible is
/// reported (and logged) as uncalibrated.
pub const MAX_FALSE_INFEASIBLE: f64 = 0.1;

/// States the calibration curve evaluates during training (a fixed stride over the dataset, so
/// it draws nothing from the training RNG).
pub const CURVE_STATES: usize = 4096;

/// Points of the calibration curve over a critic phase.
pub const CURVE_POINTS: u64 = 10;

/// The behaviour's Monte-Carlo returns of every transition, from its (s, a) onward.
pub struct BehaviourReturns {
    /// HJ return: G_t = hj_target(h_t, G_{t+1}, mask_t, γ), G = h at the episode's last
    /// transition (terminal, timeout or end of the recorded data).
    pub hj: Vec<f32>,
    /// Discounted return Σ γ^k r_{t+k} with the trainer's rewards (already scaled).
    pub reward: Vec<f32>,
}

impl BehaviourReturns {
    /// `h`, `rewards` and `masks` are the trainer's prepared columns (one row per transition).
    pub fn new(d: &Dataset, h: &[f32], rewards: &[f32], masks: &[f32], gamma: f64) -> Self {
        let n = h.len();
        let (mut hj, mut reward) = (vec![0.0f32; n], vec![0.0f32; n]);
        let order = d.by_episode_and_step();
        let g = gamma as f32;
        for (k, &i) in order.iter().enumerate().rev() {
            let i = i as usize;
            let next = order
                .get(k + 1)
                .map(|&j| j as usize)
                .filter(|&j| d.episode_index[j] == d.episode_index[i]);
            // Without a recorded successor there is nothing to bootstrap from: the return
            // ends here, as at a timeout.
            let (mask, hj_next, r_next) = match next {
                Some(j) => (masks[i], hj[j], reward[j]),
                None => (0.0, 0.0, 0.0),
            };
            hj[i] = hj_target(h[i], hj_next, mask, g);
            reward[i] = rewards[i] + g * mask * r_next;
        }
        Self { hj, reward }
    }
}

/// One critic against the behaviour's return.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CriticFit {
    /// Spearman correlation of the critic with the return over the states.
    pub rank_correlation: Option<f64>,
    /// Mean of critic − return.
    pub mean_error: f64,
    /// HJ critics: the share of states the critic calls feasible (value ≤ 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feasible: Option<f64>,
    /// HJ critics: the share of the behaviour-feasible states (return ≤ 0) it calls infeasible.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub infeasible_where_behaviour_feasible: Option<f64>,
    /// HJ critics: the share of the behaviour-infeasible states it calls feasible.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feasible_where_behaviour_infeasible: Option<f64>,
}

/// The states of one return bin: their mean return and each critic's mean.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Bin {
    pub states: usize,
    pub behaviour: f64,
    pub critics: BTreeMap<String, f64>,
}

/// All critics of one signal (HJ or reward).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Side {
    /// HJ only: the share of states from which the behaviour stayed feasible (return ≤ 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub behaviour_feasible: Option<f64>,
    pub critics: BTreeMap<String, CriticFit>,
    pub bins: Vec<Bin>,
}

/// The job result's `critic_calibration`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Calibration {
    pub states: usize,
    pub gamma: f64,
    pub hj: Side,
    pub reward: Side,
    /// The feasibility critic (`feasibility_critic`) calls at most `MAX_FALSE_INFEASIBLE` of the
    /// behaviour-feasible states infeasible.
    pub calibrated: bool,
    pub feasibility_critic: String,
    /// The curve over the critic phase (subsampled states), oldest first.
    #[serde(default)]
    pub curve: Vec<CurvePoint>,
}

/// One point of the calibration curve: the figures a convergence plot needs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CurvePoint {
    pub step: u64,
    pub behaviour_feasible: f64,
    /// Per HJ critic: feasible share, infeasible where the behaviour was feasible, rank
    /// correlation; per reward critic: rank correlation.
    pub figures: BTreeMap<String, f64>,
}

fn share(n: usize, of: usize) -> Option<f64> {
    (of > 0).then(|| n as f64 / of as f64)
}

fn fit(ret: &[f32], v: &[f32], hj: bool) -> CriticFit {
    let n = ret.len().min(v.len());
    let r64: Vec<f64> = ret[..n].iter().map(|x| f64::from(*x)).collect();
    let v64: Vec<f64> = v[..n].iter().map(|x| f64::from(*x)).collect();
    let mean_error = r64.iter().zip(&v64).map(|(r, v)| v - r).sum::<f64>() / n.max(1) as f64;
    let (mut feas, mut beh_feas, mut false_inf, mut false_feas) = (0, 0, 0, 0);
    for (r, v) in ret.iter().zip(v) {
        feas += usize::from(*v <= 0.0);
        if *r <= 0.0 {
            beh_feas += 1;
            false_inf += usize::from(*v > 0.0);
        } else {
            false_feas += usize::from(*v <= 0.0);
        }
    }
    CriticFit {
        rank_correlation: rank_correlation(&r64, &v64),
        mean_error,
        feasible: hj.then(|| share(feas, n)).flatten(),
        infeasible_where_behaviour_feasible: hj.then(|| share(false_inf, beh_feas)).flatten(),
        feasible_where_behaviour_infeasible: hj.then(|| share(false_feas, n - beh_feas)).flatten(),
    }
}

/// One signal's report: every critic against `ret`, and `BINS` equal-count bins by `ret`.
pub fn side(ret: &[f32], critics: &[(&str, &[f32])], hj: bool) -> Side {
    let n = ret.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| ret[a].total_cmp(&ret[b]));
    let bins = (0..BINS)
        .map(|b| &order[b * n / BINS..(b + 1) * n / BINS])
        .filter(|rows| !rows.is_empty())
        .map(|rows| {
            let mean = |x: &[f32]| rows.iter().map(|&i| f64::from(x[i])).sum::<f64>() / rows.len() as f64;
            Bin {
                states: rows.len(),
                behaviour: mean(ret),
                critics: critics.iter().map(|(k, v)| (k.to_string(), mean(v))).collect(),
            }
        })
        .collect();
    Side {
        behaviour_feasible: hj
            .then(|| share(ret.iter().filter(|r| **r <= 0.0).count(), n))
            .flatten(),
        critics: critics.iter().map(|(k, v)| (k.to_string(), fit(ret, v, hj))).collect(),
        bins,
    }
}

/// Critic values on a set of states (one entry per row, in the rows' order).
pub struct CriticValues {
    pub hj: Vec<(&'static str, Vec<f32>)>,
    pub reward: Vec<(&'static str, Vec<f32>)>,
}

fn view<'a>(v: &'a [(&'static str, Vec<f32>)]) -> Vec<(&'a str, &'a [f32])> {
    v.iter().map(|(k, x)| (*k, x.as_slice())).collect()
}

/// The full report on `rows` (indices into `returns`; `values` holds the critics on those rows),
/// judged by the HJ critic `feasibility`.
pub fn calibrate(
    returns: &BehaviourReturns,
    rows: &[usize],
    values: &CriticValues,
    feasibility: &str,
    gamma: f64,
) -> Calibration {
    let pick = |x: &[f32]| rows.iter().map(|&i| x[i]).collect::<Vec<f32>>();
    let hj = side(&pick(&returns.hj), &view(&values.hj), true);
    let calibrated = hj
        .critics
        .get(feasibility)
        .and_then(|c| c.infeasible_where_behaviour_feasible)
        .is_none_or(|f| f <= MAX_FALSE_INFEASIBLE);
    Calibration {
        states: rows.len(),
        gamma,
        hj,
        reward: side(&pick(&returns.reward), &view(&values.reward), false),
        calibrated,
        feasibility_critic: feasibility.to_string(),
        curve: Vec::new(),
    }
}

impl Calibration {
    /// This report as a point of the convergence curve (figures that are undefined, e.g. a
    /// correlation with a constant side, are left out).
    pub fn point(&self, step: u64) -> CurvePoint {
        let mut figures = BTreeMap::new();
        let mut put = |k: String, v: Option<f64>| {
            if let Some(v) = v.filter(|v| v.is_finite()) {
                figures.insert(k, v);
            }
        };
        for (k, c) in &self.hj.critics {
            put(format!("{k}_feasible"), c.feasible);
            put(format!("{k}_false_infeasible"), c.infeasible_where_behaviour_feasible);
            put(format!("{k}_rank"), c.rank_correlation);
        }
        for (k, c) in &self.reward.critics {
            put(format!("{k}_rank"), c.rank_correlation);
        }
        CurvePoint {
            step,
            behaviour_feasible: self.hj.behaviour_feasible.unwrap_or(0.0),
            figures,
        }
    }

    /// Logs a warning when the feasibility critic is uncalibrated (the job still finishes: the
    /// figures are in its result).
    pub fn warn_if_uncalibrated(&self, algorithm: &str) {
        if self.calibrated {
            return;
        }
        let c = self.hj.critics.get(&self.feasibility_critic);
        tracing::warn!(
            algorithm,
            critic = %self.feasibility_critic,
            infeasible_where_behaviour_feasible = c.and_then(|c| c.infeasible_where_behaviour_feasible),
            critic_feasible = c.and_then(|c| c.feasible),
            behaviour_feasible = self.hj.behaviour_feasible,
            "the safety critic is uncalibrated: it calls states infeasible from which the behaviour \
             itself stayed feasible (figures: the job result's critic_calibration; \
             docs/algorithms/sdqc.md#critic-calibration)"
        );
    }
}

impl CurvePoint {
    /// The point as progress scalars (`cal_…`), which the job's metrics and plots carry next to
    /// the losses.
    pub fn scalars(&self) -> Vec<(String, f64)> {
        let mut v = vec![("cal_behaviour_feasible".to_string(), self.behaviour_feasible)];
        v.extend(self.figures.iter().map(|(k, x)| (format!("cal_{k}"), *x)));
        v
    }
}

/// The rows the training-time curve evaluates: a fixed stride over `n` states.
pub fn curve_rows(n: usize) -> Vec<usize> {
    let stride = n.div_ceil(CURVE_STATES).max(1);
    (0..n).step_by(stride).collect()
}

/// Whether step `step` (1-based, after the update) of a `total`-step critic phase is a curve
/// point: `CURVE_POINTS` evenly spaced ones, the last at `total`.
pub fn is_curve_step(step: u64, total: u64) -> bool {
    let every = total.div_ceil(CURVE_POINTS).max(1);
    step.is_multiple_of(every) || step == total
}
