//! The `copo` job (Algorithm 1) on discrete datasets: empirical model → reward-optimal
//! visitation d^R (exact average-reward LP on the empirical model, or w_R ≡ 1 when the data
//! came from a reward-optimal policy) → the constrained projection (learned by descent–ascent,
//! or solved exactly) → a tabular policy, its cost estimate and upper confidence bound, and —
//! for gridworld datasets — an exact evaluation on the true model next to the exact optimum.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::bound::cost_upper_bound;
use super::data::{self, Empirical};
use super::exact::{self, ExactDistance};
use super::metric::{GroundMetric, pair_metric};
use super::neural::{self, NeuralConfig};
pub use super::serving::PolicyMode;
use super::serving::{TabularServing, TabularSpec};
use super::tabular::{Distance, Hyper, Problem, Sample, State, draw, lr_schedule};
use crate::algo::checkpoint;
use crate::algo::config::{Preset, check_range, deep_merge, resolve};
use crate::algo::{Progress, Stop, TrainContext, TrainError, TrainOutcome, Trainer};
use crate::dataset::Dataset;
use crate::env::tabular::TabularModel;
use crate::rng::{Rng, rng};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DistanceChoice {
    WassersteinEntropy,
    /// Plain W1: only with `solver = "exact"` (as a learning objective it is degenerate).
    Wasserstein,
    Kl,
    Chi2,
    SoftChi2,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Solver {
    /// Gradient descent–ascent on the dual (the algorithm).
    Learned,
    /// The convex program solved by clarabel (the reference).
    Exact,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EntropyBase {
    /// Σ over every pair (the paper's counting measure).
    Counting,
    /// Relative to the dataset distribution d^D (estimable from samples).
    Data,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CopoConfig {
    pub preset: Preset,
    /// Average per-step cost budget β.
    pub budget: Option<f64>,
    /// Per-episode cost limit κ, converted to β = κ / mean episode length.
    pub episode_cost_limit: Option<f64>,
    pub distance: DistanceChoice,
    /// Weight α_W of W1.
    pub alpha_w: f64,
    /// Weight α_H of the entropy term (WE) or α of the f-divergence.
    pub alpha_h: f64,
    /// Base measure m of the entropy term; default (null): counting for exact tabular
    /// expectations, the data distribution for the neural solver (the only estimable one).
    pub entropy_base: Option<EntropyBase>,
    pub ground_metric: GroundMetric,
    /// Grid width for the euclidean / l1-cell metrics (default: from the dataset's gridworld
    /// metadata).
    pub grid_width: Option<usize>,
    /// Algorithm 1 line 1: the data came from a reward-optimal policy, so d^R = d^D (w_R ≡ 1).
    pub reward_optimal_data: bool,
    pub solver: Solver,
    /// Learned solver: transitions per step; 0 = exact expectations under the empirical model.
    pub batch_size: usize,
    pub steps: u64,
    pub lr_tables: f64,
    pub lr_scalars: f64,
    pub lr_policy: f64,
    /// Final learning-rate fraction of the cosine schedule.
    pub lr_floor: f64,
    /// κ_L of the all-pairs Lipschitz penalty on the critic g.
    pub lipschitz_penalty: f64,
    /// The returned policy's estimated cost may exceed β by this much (per step, absolute)
    /// before the job reports the budget infeasible…
    pub feasibility_tolerance: f64,
    /// …and by at most this fraction of β (the smaller slack wins: an absolute 0.02 is more
    /// than half of a hazard-nav β of 0.033).
    pub feasibility_tolerance_relative: f64,
    /// Confidence level of the cost upper bound.
    pub confidence: f64,
    /// Discrete datasets: the projection is re-solved at a tightened budget until the cost's
    /// upper confidence bound, not its estimate, meets β (`budget_target` in the result), and
    /// `feasible` is decided on that bound. Off: the projection meets β with its estimate.
    pub constrain_upper_bound: bool,
    /// Keep a policy whose estimated cost exceeds the allowance (`cost_allowed`): the job
    /// succeeds with `"feasible": false`. By default such a job fails with the figures.
    pub allow_infeasible: bool,
    pub policy_mode: PolicyMode,
    pub checkpoint_every: u64,
    pub report_every: u64,
    /// The continuous-dataset solver (`neural::NeuralConfig`); unused on discrete datasets.
    pub neural: NeuralConfig,
}

fn defaults(p: Preset) -> Value {
    // λ moves at most ~lr_scalars per step: short runs need a larger rate to reach λ*.
    let (steps, lr_scalars) = match p {
        Preset::Tiny => (5_000, 5e-3),
        Preset::CpuSmall => (30_000, 1e-3),
        Preset::Paper => (50_000, 1e-3),
    };
    json!({
        "budget": null, "episode_cost_limit": null, "distance": "wasserstein-entropy", "alpha_w": 1.0,
        "alpha_h": 0.1, "entropy_base": null, "ground_metric": "euclidean", "grid_width": null,
        "reward_optimal_data": false, "solver": "learned", "batch_size": 0, "steps": steps,
        "lr_tables": 1e-2, "lr_scalars": lr_scalars, "lr_policy": 1e-2, "lr_floor": 0.01,
        "lipschitz_penalty": 100.0, "feasibility_tolerance": 0.02,
        "feasibility_tolerance_relative": 0.1, "confidence": 0.95, "constrain_upper_bound": true,
        "allow_infeasible": false,
        "policy_mode": "stochastic", "checkpoint_every": steps / 5, "report_every": 100,
        "neural": neural::defaults(p),
    })
}

/// Which algorithm's config is parsed: the paper's COPO, or the episode projection
/// (`episode-bc`), which shares COPO's budget, staging and served-estimate keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    Copo,
    EpisodeBc,
}

impl CopoConfig {
    /// The `copo` job's config: the episode projection's keys are refused with the algorithm
    /// that has them.
    pub fn parse(v: &Value) -> Result<(Self, Value), crate::algo::config::ConfigError> {
        Self::parse_as(v, Method::Copo)
    }

    pub fn parse_as(v: &Value, method: Method) -> Result<(Self, Value), crate::algo::config::ConfigError> {
        let (c, mut echo): (CopoConfig, Value) = match method {
            Method::Copo => resolve(v, defaults)?,
            Method::EpisodeBc => resolve(v, |p| {
                let mut d = defaults(p);
                deep_merge(&mut d["neural"], neural::episode_defaults());
                d
            })?,
        };
        match method {
            Method::Copo => {
                if let Some((k, value)) = c.neural.episode_key_in_use() {
                    return Err(format!(
                        "`neural.{k}`: {value} belongs to the episode projection, which is its own algorithm since 2026-12-24: submit this config with algorithm `episode-bc` (docs/algorithms/episode-bc.md); `copo` is the paper's dual"
                    ).into());
                }
                // Keys given at their COPO values are accepted (an older job's resolved config)
                // and not echoed: they are not COPO's.
                if let Some(n) = echo.get_mut("neural").and_then(Value::as_object_mut) {
                    for k in neural::episode_defaults()
                        .as_object()
                        .into_iter()
                        .flat_map(|m| m.keys())
                    {
                        n.remove(k);
                    }
                }
            }
            Method::EpisodeBc => {
                if c.neural.projection != neural::Projection::Episodes {
                    return Err(
                        "`neural.projection`: `episode-bc` projects onto mixtures of the data's episodes only; the dual is algorithm `copo`".into(),
                    );
                }
            }
        }
        check_range("steps", c.steps, 1, 100_000_000)?;
        check_range("batch_size", c.batch_size, 0, 1 << 20)?;
        check_range("checkpoint_every", c.checkpoint_every, 1, u64::MAX)?;
        check_range("report_every", c.report_every, 1, u64::MAX)?;
        data::check_budget_keys(c.budget, c.episode_cost_limit)?;
        for (k, v) in [
            ("alpha_w", c.alpha_w),
            ("alpha_h", c.alpha_h),
            ("lr_tables", c.lr_tables),
            ("lr_scalars", c.lr_scalars),
            ("lr_policy", c.lr_policy),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`{k}`: {v} must be > 0").into());
            }
        }
        for (k, v) in [
            ("feasibility_tolerance", c.feasibility_tolerance),
            ("feasibility_tolerance_relative", c.feasibility_tolerance_relative),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!("`{k}`: {v} must be >= 0").into());
            }
        }
        if !(c.confidence > 0.0 && c.confidence < 1.0) {
            return Err(format!("`confidence`: {} is outside (0, 1)", c.confidence).into());
        }
        if !(0.0..=1.0).contains(&c.lr_floor) {
            return Err(format!("`lr_floor`: {} is outside [0, 1]", c.lr_floor).into());
        }
        if c.distance == DistanceChoice::Wasserstein && c.solver == Solver::Learned {
            return Err(
                "`distance`: \"wasserstein\" (W1 alone) is only available with `solver: \"exact\"`; its dual is degenerate as a learning objective — use \"wasserstein-entropy\"".into(),
            );
        }
        c.neural.check()?;
        if c.batch_size > 0
            && c.entropy_base == Some(EntropyBase::Counting)
            && c.distance == DistanceChoice::WassersteinEntropy
        {
            return Err(
                "`entropy_base`: \"counting\" needs exact expectations (`batch_size: 0`); minibatches need \"data\""
                    .into(),
            );
        }
        Ok((c, echo))
    }

    /// The largest estimated cost per step the job accepts for budget β.
    pub fn cost_allowed(&self, beta: f64) -> f64 {
        beta + self
            .feasibility_tolerance
            .min(self.feasibility_tolerance_relative * beta)
    }

    fn learned_distance(&self) -> Distance {
        match self.distance {
            DistanceChoice::WassersteinEntropy | DistanceChoice::Wasserstein => Distance::WassersteinEntropy,
            DistanceChoice::Kl => Distance::Kl,
            DistanceChoice::Chi2 => Distance::Chi2,
            DistanceChoice::SoftChi2 => Distance::SoftChi2,
        }
    }
}

pub struct Copo {
    pub config: CopoConfig,
    pub seed: u64,
}

#[derive(Serialize, Deserialize)]
struct Checkpoint {
    state: State,
    rng: Rng,
    /// Margin round (0 = the solve at β) and the budget that round constrains.
    #[serde(default)]
    round: u32,
    #[serde(default)]
    target: Option<f64>,
}

/// Re-solves after the first at most this many times. The first solve measures the bound's
/// excess over β — the bound's width plus the solver's own bias (the learned one lands where
/// d*, not the extracted policy, meets its target) — and the re-solve, from scratch on the same
/// seed so the bias repeats, is asked for β less that excess.
const MARGIN_ROUNDS: u32 = 2;
/// The bound "meets" β within this (per step): the learned solver's resolution.
const MARGIN_TOLERANCE: f64 = 1e-3;

/// The pieces every stage shares.
pub(crate) struct Setup {
    pub emp: Empirical,
    pub d_ref: Vec<f64>,
    pub metric: Vec<f64>,
    pub base: Vec<f64>,
    pub budget: data::Budget,
    pub width: usize,
}

fn grid_width(c: &CopoConfig, d: &Dataset, states: usize) -> Result<usize, TrainError> {
    if c.ground_metric == GroundMetric::Discrete {
        return Ok(states);
    }
    if let Some(w) = c.grid_width.or_else(|| data::gridworld_of(d).map(|g| g.size)) {
        if w * w != states {
            return Err(TrainError::Config(format!(
                "`grid_width`: {w}×{w} cells do not match the dataset's {states} states"
            )));
        }
        return Ok(w);
    }
    Err(TrainError::Config(format!(
        "`ground_metric` {:?} needs grid coordinates: set `grid_width`, or use \"discrete\"",
        c.ground_metric
    )))
}

fn setup(c: &CopoConfig, d: &Dataset) -> Result<Setup, TrainError> {
    let emp = data::empirical(d)?;
    let budget = data::budget(d, c.budget, c.episode_cost_limit)?;
    let (ns, na) = (emp.model.states, emp.model.actions);
    let width = grid_width(c, d, ns)?;
    let d_ref = if c.reward_optimal_data {
        emp.d_data.clone()
    } else {
        exact::cmdp_lp(&emp.model, None, 1.0).map_err(|e| TrainError::Compute(format!("reward-optimal LP: {e}")))?
    };
    let base = match c.entropy_base.unwrap_or(EntropyBase::Counting) {
        EntropyBase::Counting => vec![1.0; ns * na],
        EntropyBase::Data => emp.d_data.clone(),
    };
    Ok(Setup {
        metric: pair_metric(c.ground_metric, width, na),
        emp,
        d_ref,
        base,
        budget,
        width,
    })
}

fn exact_distance(c: &CopoConfig) -> ExactDistance {
    match c.distance {
        DistanceChoice::Wasserstein => ExactDistance::W1 { alpha_w: c.alpha_w },
        DistanceChoice::WassersteinEntropy => ExactDistance::WassersteinEntropy {
            alpha_w: c.alpha_w,
            alpha_h: c.alpha_h,
        },
        // The exact program covers KL; χ² variants are compared through KL's reference.
        DistanceChoice::Kl | DistanceChoice::Chi2 | DistanceChoice::SoftChi2 => ExactDistance::Kl { alpha: c.alpha_h },
    }
}

fn rates_json(model: &TabularModel, occupancy: &[f64]) -> Value {
    let r = model.rates(occupancy);
    json!({"reward": r.reward, "cost": r.cost})
}

/// The exact evaluation of a gridworld result: the true model, its unconstrained optimum, and
/// the JSON block (the policy on the true model, the CMDP optimum at β, the unconstrained one).
pub(crate) struct GridworldExact {
    pub truth: TabularModel,
    pub unconstrained: Vec<f64>,
    pub json: Value,
}

pub(crate) fn gridworld_exact(d: &Dataset, pi: &[f64], beta: f64) -> Option<GridworldExact> {
    let truth = data::gridworld_of(d)?.model();
    let policy = truth.evaluate_average(pi);
    let optimum = exact::cmdp_lp(&truth, Some(beta), 1.0)
        .map(|o| rates_json(&truth, &o))
        .unwrap_or_else(|e| json!({"error": e.to_string()}));
    let unconstrained = exact::cmdp_lp(&truth, None, 1.0).ok()?;
    let json = json!({
        "model": "true gridworld model, average reward from the centre (Cesàro limit)",
        "policy": {"reward": policy.reward, "cost": policy.cost},
        "optimum": optimum,
        "unconstrained": rates_json(&truth, &unconstrained),
    });
    Some(GridworldExact {
        truth,
        unconstrained,
        json,
    })
}

/// A solved projection.
struct Solved {
    pi: Vec<f64>,
    /// λ of the learned dual (the exact program's multiplier is not extracted).
    lambda: Option<f64>,
    /// Final dual value (learned) or the exact objective.
    dual: Option<f64>,
    critic_lipschitz: Option<f64>,
    /// The budget the last round constrained (β less the margin) and the rounds after the first.
    target: f64,
    rounds: u32,
    /// The returned policy on the empirical model (computed once, by the last round).
    assessed: Assessed,
}

/// A policy on the empirical model: its occupancy, rates and the cost's upper bound.
struct Assessed {
    occ: Vec<f64>,
    est: crate::env::tabular::Rates,
    bound: super::bound::CostBound,
}

fn assess(s: &Setup, pi: &[f64], confidence: f64) -> Assessed {
    let model = &s.emp.model;
    let occ = model.average_occupancy(pi);
    let est = model.rates(&occ);
    let tau: Vec<f64> = occ
        .iter()
        .zip(&s.emp.d_data)
        .map(|(o, dd)| if *dd > 0.0 { o / dd } else { 0.0 })
        .collect();
    let bound = cost_upper_bound(&s.emp.samples, &tau, model.states, model.actions, confidence);
    Assessed { occ, est, bound }
}

/// The budget of the next margin round, or None when this round's bound meets β. The bound's
/// excess over β moves the target (down, or back up after an overshoot, never above β).
fn next_target(s: &Setup, c: &CopoConfig, a: &Assessed, target: f64, round: u32) -> Option<f64> {
    if !c.constrain_upper_bound || round >= MARGIN_ROUNDS {
        return None;
    }
    let beta = s.budget.beta;
    let excess = a.bound.upper - beta;
    if excess.abs() <= MARGIN_TOLERANCE || (excess < 0.0 && target >= beta) {
        return None;
    }
    let next = (target - excess).min(beta);
    (next > 0.0).then_some(next)
}

impl Copo {
    fn projection_exact(&self, s: &Setup, ctx: &mut dyn TrainContext) -> Result<Solved, TrainError> {
        let (mut target, mut round) = (s.budget.beta, 0);
        loop {
            let p = exact::projection(
                &s.emp.model,
                &s.d_ref,
                target,
                exact_distance(&self.config),
                &s.metric,
                &s.base,
            )
            .map_err(|e| TrainError::Data(format!("exact projection at β = {target}: {e}")))?;
            let pi = exact::policy_from_occupancy(&p.d, s.emp.model.actions);
            let assessed = assess(s, &pi, self.config.confidence);
            match next_target(s, &self.config, &assessed, target, round) {
                Some(t) => {
                    report_margin(ctx, round + 1, t);
                    (target, round) = (t, round + 1);
                }
                None => {
                    return Ok(Solved {
                        pi,
                        lambda: None,
                        dual: Some(p.objective),
                        critic_lipschitz: None,
                        target,
                        rounds: round,
                        assessed,
                    });
                }
            }
        }
    }

    fn projection_learned(&self, s: &Setup, ctx: &mut dyn TrainContext) -> Result<Solved, TrainError> {
        let c = &self.config;
        let (ns, na) = (s.emp.model.states, s.emp.model.actions);
        let mut problem = Problem {
            model: s.emp.model.clone(),
            d_ref: s.d_ref.clone(),
            base: s.base.clone(),
            metric: s.metric.clone(),
            budget: s.budget.beta,
            distance: c.learned_distance(),
            alpha_w: c.alpha_w,
            alpha: c.alpha_h,
            lipschitz_penalty: c.lipschitz_penalty,
        };
        let samples: Vec<Sample> = s
            .emp
            .samples
            .iter()
            .map(|smp| Sample {
                w_ref: if s.emp.d_data[smp.x] > 0.0 {
                    s.d_ref[smp.x] / s.emp.d_data[smp.x]
                } else {
                    0.0
                },
                ..*smp
            })
            .collect();
        let mut cp = match ctx.load_checkpoint()? {
            Some(bytes) => checkpoint::decode::<Checkpoint>(&bytes)?.0,
            None => Checkpoint {
                state: State::new(ns, na),
                rng: rng(self.seed),
                round: 0,
                target: None,
            },
        };
        let hyper = Hyper {
            lr_tables: c.lr_tables,
            lr_scalars: c.lr_scalars,
            lr_policy: c.lr_policy,
        };
        let mut batch = Vec::with_capacity(c.batch_size);
        let mut last = None;
        let assessed = loop {
            let target = cp.target.unwrap_or(s.budget.beta);
            problem.budget = target;
            // Each round is a full solve; the step counter runs on across rounds.
            let start = u64::from(cp.round) * c.steps;
            let end = start + c.steps;
            while cp.state.step < end {
                if let Some(stop) = ctx.stop_requested() {
                    if stop == Stop::Shutdown {
                        ctx.save_checkpoint(
                            round_phase(cp.round),
                            cp.state.step,
                            checkpoint::encode(&cp, &[])?,
                            false,
                        )?;
                    }
                    return Err(TrainError::Stopped(stop));
                }
                let scale = lr_schedule(cp.state.step - start, c.steps, c.lr_floor);
                let stats = if c.batch_size > 0 {
                    draw(&samples, c.batch_size, &mut cp.rng, &mut batch);
                    problem.step(&mut cp.state, &hyper, scale, Some(&batch))
                } else {
                    problem.step(&mut cp.state, &hyper, scale, None)
                };
                if !stats.dual.is_finite() {
                    return Err(TrainError::Compute(format!(
                        "the dual diverged at step {} (λ = {}); lower the learning rates",
                        cp.state.step, cp.state.lambda
                    )));
                }
                last = Some(stats);
                let step = cp.state.step;
                if step % c.report_every == 0 || step == end {
                    ctx.report(&Progress {
                        phase: "projection".into(),
                        step,
                        total: end,
                        scalars: BTreeMap::from([
                            ("dual".to_string(), stats.dual),
                            ("lambda".to_string(), stats.lambda),
                            ("cost".to_string(), stats.cost),
                            ("mass_error".to_string(), stats.mass_error),
                            ("budget_target".to_string(), target),
                        ]),
                    });
                }
                if step % c.checkpoint_every == 0 && step < end {
                    ctx.save_checkpoint(round_phase(cp.round), step, checkpoint::encode(&cp, &[])?, false)?;
                }
            }
            let assessed = assess(s, &cp.state.policy(na), c.confidence);
            match next_target(s, c, &assessed, target, cp.round) {
                Some(t) => {
                    report_margin(ctx, cp.round + 1, t);
                    let mut state = State::new(ns, na);
                    state.step = end;
                    cp = Checkpoint {
                        state,
                        rng: rng(self.seed),
                        round: cp.round + 1,
                        target: Some(t),
                    };
                }
                None => break assessed,
            }
        };
        ctx.save_checkpoint(
            round_phase(cp.round),
            cp.state.step,
            checkpoint::encode(&cp, &[])?,
            true,
        )?;
        Ok(Solved {
            pi: cp.state.policy(na),
            lambda: Some(cp.state.lambda),
            dual: last.map(|s| s.dual),
            critic_lipschitz: problem
                .distance
                .uses_critic()
                .then(|| problem.critic_lipschitz(&cp.state)),
            target: cp.target.unwrap_or(s.budget.beta),
            rounds: cp.round,
            assessed,
        })
    }
}

/// Checkpoint phase of a round: a margin re-solve's checkpoints hold a policy mid-solve at a
/// tightened budget, so they are told apart from the first solve's (which are evaluable).
pub const PHASE_MARGIN: &str = "projection-margin";

fn round_phase(round: u32) -> &'static str {
    if round == 0 { "projection" } else { PHASE_MARGIN }
}

fn report_margin(ctx: &mut dyn TrainContext, round: u32, target: f64) {
    ctx.report(&Progress {
        phase: "margin".into(),
        step: u64::from(round),
        total: u64::from(MARGIN_ROUNDS),
        scalars: BTreeMap::from([("budget_target".to_string(), target)]),
    });
}

impl Copo {
    /// Continuous datasets: the neural solver, after AlgaeDICE π_R and its DICE ratio w_R
    /// unless the data came from a reward-optimal policy (then w_R ≡ 1).
    fn run_neural(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        let c = &self.config;
        if c.entropy_base == Some(EntropyBase::Counting) {
            return Err(TrainError::Config(
                "`entropy_base`: \"counting\" sums over every state-action pair, which a continuous dataset cannot do; use \"data\" (the default here)".into(),
            ));
        }
        if c.solver == Solver::Exact {
            return Err(TrainError::Config(
                "`solver`: \"exact\" needs discrete observations and actions (a tabular model)".into(),
            ));
        }
        let budget = data::budget(d, c.budget, c.episode_cost_limit)?;
        let objective = neural::Objective {
            distance: c.learned_distance(),
            alpha_w: c.alpha_w,
            scale: c.alpha_h,
            budget: budget.beta,
            confidence: c.confidence,
        };
        let stochastic = c.policy_mode == PolicyMode::Stochastic;
        let mut p = super::prepared::prepare(d)?;
        let out = if c.reward_optimal_data {
            super::staged::project(&c.neural, &objective, self.seed, stochastic, budget.source, &p, ctx)?
        } else {
            super::staged::run(&c.neural, &objective, self.seed, stochastic, budget.source, &mut p, ctx)?
        };
        let mut result = out.result;
        // Feasibility is the served actor's, by FQE on the same data: d* is what the dual
        // projected, not what the extracted actor does.
        let served = super::served::estimate(
            &out.artifact,
            d,
            &p,
            super::served::Settings {
                config: &c.neural.served_estimate,
                net: (c.neural.hidden, c.neural.layers),
                confidence: c.confidence,
            },
            self.seed,
            ctx,
        )?;
        result["served_policy"] = served.to_json();
        let allowed = c.cost_allowed(budget.beta);
        let feasible = served.cost_upper_bound <= allowed;
        if !feasible {
            let msg = format!(
                "budget β = {:.4} is not met: the served policy's estimated cost is {:.4} per step (FQE over {} bootstrap replicates, upper bound {:.4} at {:.0} %), above the allowed {allowed:.4}; the projection d* estimated {:.4} (λ = {:.3}); raise the budget, or set `allow_infeasible: true` to keep the policy flagged \"feasible\": false",
                budget.beta,
                served.cost_estimate,
                served.replicates.len(),
                served.cost_upper_bound,
                100.0 * served.confidence,
                out.cost_estimate,
                result["lambda"].as_f64().unwrap_or(f64::NAN),
            );
            if !c.allow_infeasible {
                return Err(TrainError::Data(msg));
            }
            tracing::warn!(%msg, "kept an infeasible policy (`allow_infeasible`)");
        }
        result["cost_allowed"] = json!(allowed);
        result["feasible"] = json!(feasible);
        result["feasible_by"] = json!("served_policy.cost_upper_bound");
        Ok(TrainOutcome {
            artifact: out.artifact,
            result,
        })
    }
}

impl Trainer for Copo {
    fn run(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        let c = &self.config;
        if matches!(d.observation_space, crate::dataset::Space::Box { .. })
            || matches!(d.action_space, crate::dataset::Space::Box { .. })
        {
            return self.run_neural(d, ctx);
        }
        let s = setup(c, d)?;
        let (ns, na) = (s.emp.model.states, s.emp.model.actions);
        ctx.report(&Progress {
            phase: "model".into(),
            step: 1,
            total: 1,
            scalars: BTreeMap::from([
                ("pairs_seen".to_string(), s.emp.seen as f64),
                ("budget".to_string(), s.budget.beta),
            ]),
        });
        let Solved {
            pi,
            lambda,
            dual,
            critic_lipschitz,
            target,
            rounds,
            assessed: Assessed { occ, est, bound },
        } = match c.solver {
            Solver::Learned => self.projection_learned(&s, ctx)?,
            Solver::Exact => self.projection_exact(&s, ctx)?,
        };
        let reference = s.emp.model.rates(&s.d_ref);
        let (judged, judged_by) = if c.constrain_upper_bound {
            (bound.upper, "cost_upper_bound")
        } else {
            (est.cost, "cost_estimate")
        };
        let feasible = judged <= c.cost_allowed(s.budget.beta);
        if !feasible && !c.allow_infeasible {
            let hint = if c.distance == DistanceChoice::WassersteinEntropy {
                "λ may not have reached its optimum: raise `steps` or `lr_scalars`, or the budget"
            } else {
                "an f-divergence cannot move the policy off the reference's support; try \"wasserstein-entropy\" or a larger budget"
            };
            return Err(TrainError::Data(format!(
                "budget β = {:.4} is infeasible for this projection: the returned policy's estimated cost is {:.4}, its upper bound {:.4} at {:.0} % (projected at β = {target:.4} after {rounds} margin rounds, λ = {:.3}), above the allowed {:.4}; {hint} (`allow_infeasible: true` keeps the policy, flagged \"feasible\": false)",
                s.budget.beta,
                est.cost,
                bound.upper,
                100.0 * bound.confidence,
                lambda.unwrap_or(f64::NAN),
                c.cost_allowed(s.budget.beta),
            )));
        }
        let w1 = exact::wasserstein1(&occ, &s.d_ref, &s.metric).unwrap_or(f64::NAN);
        let mut result = json!({
            "budget": s.budget.beta,
            "cost_allowed": c.cost_allowed(s.budget.beta),
            "feasible": feasible,
            "feasible_by": judged_by,
            "budget_on": if c.constrain_upper_bound { "upper-bound" } else { "estimate" },
            "budget_target": target,
            "margin": s.budget.beta - target,
            "margin_rounds": rounds,
            "budget_source": s.budget.source,
            "distance": c.distance,
            "solver": c.solver,
            "lambda": lambda,
            "dual": dual,
            "critic_lipschitz": critic_lipschitz,
            "cost_estimate": est.cost,
            "reward_estimate": est.reward,
            "cost_upper_bound": bound.upper,
            "confidence": bound.confidence,
            "w1_to_reference": w1,
            "reference": {"reward": reference.reward, "cost": reference.cost},
            "pairs_seen": s.emp.seen,
            "pairs": ns * na,
            "grid_width": s.width,
        });
        if let Some(ex) = gridworld_exact(d, &pi, s.budget.beta) {
            // The exact projection on the true model, for comparison with the learned one: at β,
            // and at the margin's target (what the learned solver was asked for).
            let d_ref = if c.reward_optimal_data {
                &s.d_ref
            } else {
                &ex.unconstrained
            };
            let tm = &ex.truth;
            let exact_at = |beta: f64| match exact::projection(tm, d_ref, beta, exact_distance(c), &s.metric, &s.base) {
                Ok(p) => {
                    let r = tm.rates(&p.d);
                    json!({"budget": beta, "reward": r.reward, "cost": r.cost, "w1": p.w1, "distance": format!("{:?}", exact_distance(c))})
                }
                Err(e) => json!({"budget": beta, "error": e.to_string()}),
            };
            let mut block = ex.json;
            block["projection"] = exact_at(s.budget.beta);
            block["projection_at_target"] = if target == s.budget.beta {
                block["projection"].clone()
            } else {
                exact_at(target)
            };
            result["exact"] = block;
        }
        let tabular = TabularSpec {
            states: ns,
            actions: na,
            mode: c.policy_mode,
        };
        Ok(TrainOutcome {
            artifact: TabularServing::artifact(&pi, tabular, est.cost, Some(bound.upper))?,
            result,
        })
    }
}
