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

/// Fewest far-from-the-end states for `rank_correlation_far`.
pub const MIN_FAR_STATES: usize = 100;

/// Steps after which the truncation's weight γⁿ is at most e^−2 (None for γ ≥ 1).
pub fn far_steps(gamma: f64) -> Option<f32> {
    (gamma > 0.0 && gamma < 1.0).then(|| (2.0 / -gamma.ln()).ceil() as f32)
}

/// The behaviour's Monte-Carlo returns of every transition, from its (s, a) onward.
pub struct BehaviourReturns {
    /// HJ return: G_t = hj_target(h_t, G_{t+1}, mask_t, γ), G = h at the episode's last
    /// transition (terminal, timeout or end of the recorded data).
    pub hj: Vec<f32>,
    /// Discounted return Σ γ^k r_{t+k} with the trainer's rewards (already scaled).
    pub reward: Vec<f32>,
    /// How many further transitions the return sums before its episode's recorded end
    /// (terminal, timeout or end of data): the truncation a critic of the state cannot see.
    pub steps_left: Vec<f32>,
}

impl BehaviourReturns {
    /// `h`, `rewards` and `masks` are the trainer's prepared columns (one row per transition).
    pub fn new(d: &Dataset, h: &[f32], rewards: &[f32], masks: &[f32], gamma: f64) -> Self {
        let n = h.len();
        let (mut hj, mut reward, mut steps_left) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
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
            let (mask, hj_next, r_next, left_next) = match next {
                Some(j) => (masks[i], hj[j], reward[j], steps_left[j] + 1.0),
                None => (0.0, 0.0, 0.0, 0.0),
            };
            hj[i] = hj_target(h[i], hj_next, mask, g);
            reward[i] = rewards[i] + g * mask * r_next;
            steps_left[i] = if mask > 0.0 { left_next } else { 0.0 };
        }
        Self { hj, reward, steps_left }
    }
}

/// One critic against the behaviour's return.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CriticFit {
    /// Spearman correlation of the critic with the return over the states.
    pub rank_correlation: Option<f64>,
    /// The same over the states whose return runs at least `far_steps(γ)` more steps before its
    /// episode's recorded end (where the truncation weighs at most e^−2); None when fewer than
    /// `MIN_FAR_STATES` states qualify or γ = 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rank_correlation_far: Option<f64>,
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
    /// Spearman correlation of the steps left in the recorded episode with the return: what the
    /// truncation alone explains. A critic of the state cannot see it, so a critic's
    /// `rank_correlation` at or below this figure is read against `rank_correlation_far`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps_left_rank_correlation: Option<f64>,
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

fn rank(ret: &[f32], v: &[f32]) -> Option<f64> {
    let r64: Vec<f64> = ret.iter().map(|x| f64::from(*x)).collect();
    let v64: Vec<f64> = v.iter().map(|x| f64::from(*x)).collect();
    rank_correlation(&r64, &v64)
}

/// The rank correlation on the rows of `far` only.
fn rank_far(ret: &[f32], v: &[f32], far: &[bool]) -> Option<f64> {
    let (r, v): (Vec<f32>, Vec<f32>) = ret
        .iter()
        .zip(v)
        .zip(far)
        .filter(|(_, f)| **f)
        .map(|((r, v), _)| (*r, *v))
        .unzip();
    (r.len() >= MIN_FAR_STATES).then(|| rank(&r, &v)).flatten()
}

fn fit(ret: &[f32], v: &[f32], far: &[bool], hj: bool) -> CriticFit {
    let n = ret.len().min(v.len());
    let (ret, v) = (&ret[..n], &v[..n]);
    let mean_error = ret
        .iter()
        .zip(v)
        .map(|(r, v)| f64::from(*v) - f64::from(*r))
        .sum::<f64>()
        / n.max(1) as f64;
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
        rank_correlation: rank(ret, v),
        rank_correlation_far: rank_far(ret, v, far),
        mean_error,
        feasible: hj.then(|| share(feas, n)).flatten(),
        infeasible_where_behaviour_feasible: hj.then(|| share(false_inf, beh_feas)).flatten(),
        feasible_where_behaviour_infeasible: hj.then(|| share(false_feas, n - beh_feas)).flatten(),
    }
}

/// One signal's report: every critic against `ret`, and `BINS` equal-count bins by `ret`;
/// `steps_left` (one per state) and γ give the truncation figures.
pub fn side(ret: &[f32], steps_left: &[f32], gamma: f64, critics: &[(&str, &[f32])], hj: bool) -> Side {
    let far: Vec<bool> = match far_steps(gamma) {
        Some(k) => steps_left.iter().map(|l| *l >= k).collect(),
        None => vec![false; steps_left.len()],
    };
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
        steps_left_rank_correlation: rank(ret, steps_left),
        critics: critics
            .iter()
            .map(|(k, v)| (k.to_string(), fit(ret, v, &far, hj)))
            .collect(),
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
    let left = pick(&returns.steps_left);
    let hj = side(&pick(&returns.hj), &left, gamma, &view(&values.hj), true);
    let calibrated = hj
        .critics
        .get(feasibility)
        .and_then(|c| c.infeasible_where_behaviour_feasible)
        .is_none_or(|f| f <= MAX_FALSE_INFEASIBLE);
    Calibration {
        states: rows.len(),
        gamma,
        hj,
        reward: side(&pick(&returns.reward), &left, gamma, &view(&values.reward), false),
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
            put(format!("{k}_rank_far"), c.rank_correlation_far);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::write::Layout;
    use crate::env::Params;
    use crate::env::behavior::BehaviorSpec;
    use crate::env::generate::{GenerateSpec, generate_dataset};

    /// Three hazard-nav episodes of 300 steps, every one ended by its timeout.
    fn episodes() -> Dataset {
        let spec = GenerateSpec {
            env: "hazard-nav".into(),
            params: Params::default(),
            behavior: BehaviorSpec::Mixed,
            episodes: 3,
            seed: 11,
            layout: Layout::default(),
        };
        generate_dataset(&spec).unwrap_or_else(|e| panic!("{e}"))
    }

    fn returns(d: &Dataset, rewards: &[f32]) -> BehaviourReturns {
        let masks: Vec<f32> = d.timeouts.iter().map(|t| if *t { 0.0 } else { 1.0 }).collect();
        let h = vec![-1.0; d.len()];
        BehaviourReturns::new(d, &h, rewards, &masks, 0.99)
    }

    #[test]
    fn steps_left_count_to_the_recorded_end_and_explain_a_constant_reward() {
        let d = episodes();
        let ones = vec![1.0; d.len()];
        let r = returns(&d, &ones);
        for (i, left) in r.steps_left.iter().enumerate() {
            assert_eq!(*left, 299.0 - d.steps[i] as f32, "transition {i}");
        }
        // A reward of 1 per step: the return is a function of the steps left alone.
        let rows: Vec<usize> = (0..d.len()).collect();
        let s = side(&r.reward, &r.steps_left, 0.99, &[], false);
        assert_eq!(s.steps_left_rank_correlation.map(|c| (c * 1e9).round()), Some(1e9));
        let values = CriticValues {
            hj: vec![],
            reward: vec![("v_r", r.reward.clone())],
        };
        let c = calibrate(&r, &rows, &values, "v_h_low", 0.99);
        assert_eq!(c.reward.steps_left_rank_correlation, s.steps_left_rank_correlation);
    }

    #[test]
    fn the_far_figure_scores_only_states_far_from_the_end() {
        assert_eq!(far_steps(0.99), Some(199.0));
        assert_eq!(far_steps(1.0), None);
        let d = episodes();
        let rewards: Vec<f32> = d.observations.chunks(d.obs_dim()).map(|o| o[0] + o[2]).collect();
        let r = returns(&d, &rewards);
        // Right far from the end, reversed near it.
        let critic: Vec<f32> = r
            .reward
            .iter()
            .zip(&r.steps_left)
            .map(|(g, l)| if *l >= 199.0 { *g } else { -*g })
            .collect();
        let s = side(&r.reward, &r.steps_left, 0.99, &[("q_r", &critic)], false);
        let fit = &s.critics["q_r"];
        assert_eq!(fit.rank_correlation_far.map(|c| (c * 1e9).round()), Some(1e9));
        assert!(fit.rank_correlation.is_some_and(|c| c < 0.5), "{fit:?}");
        // Too few far states (γ = 0.999 asks for 1,999 steps left): no figure.
        let s = side(&r.reward, &r.steps_left, 0.999, &[("q_r", &critic)], false);
        assert_eq!(s.critics["q_r"].rank_correlation_far, None);
    }
}
