//! BPLC on datasets with continuous observations or actions (Le et al.'s neural
//! version): the same Lagrangian game as the tabular one, with fitted best responses and
//! fitted evaluation on a finite action set (`action_grid`: the box discretized per
//! dimension). Each round t:
//!
//!   π_t   = greedy(FQI(r − λ_t·c))                   (warm-started from π_{t−1}'s network)
//!   R_t, G_t = FQE(π_t) at the episode starts        ((1−γ)-normalized, per-step units)
//!   λ_{t+1} = exponentiated gradient on [G_t − β, 0] (phantom coordinate absorbs slack)
//!
//! and the duality gap of the averaged strategies uses a best response to λ̄ (FQI + FQE
//! again). Offline, FQI's max over actions the data never took at a state extrapolates and
//! FQE of such a policy diverges (measured: per-step cost estimates of 3–6 on `velocity-runner`
//! with a cost ≤ 1), so by default the best responses choose only among supported actions —
//! discrete BCQ's rule with a behaviour classifier (`support_threshold`, 0 = plain BPLC). The output is the uniform mixture of π_1..π_T: **one member per episode** (the
//! mixture is defined at the trajectory level; `policy::q_mixture` picks the member from the
//! episode's seed). Deterministic mode serves the best response to the final λ̄ instead — a
//! single policy, which need not meet the budget (mixing is what makes BPLC feasible).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::action_grid::ActionGrid;
use super::bc::{Encoding, encoding_for};
use super::bplc::{duality_gap, eg_step, mean_rates};
use super::fqi::{self, FitConfig, Next, QNet, Shape, Transitions};
use crate::algo::checkpoint;
use crate::algo::config::{Preset, check_range};
use crate::algo::copo::data;
use crate::algo::copo::train::PolicyMode;
use crate::algo::nn::fasttrain::mlp::MlpWork;
use crate::algo::{Artifact, Progress, TrainContext, TrainError, TrainOutcome};
use crate::dataset::Dataset;
use crate::rng::derive;

/// `config.neural` of a `bplc` job (unused on discrete datasets).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FqiConfig {
    /// Values per action dimension of the discretized box (bounds included).
    pub action_levels: usize,
    pub hidden: usize,
    pub layers: usize,
    pub batch_size: usize,
    pub gamma: f64,
    /// Target refreshes per FQI / FQE fit, and Adam steps between refreshes.
    pub fqi_rounds: u64,
    pub fqe_rounds: u64,
    pub steps_per_round: u64,
    pub lr: f64,
    /// Discrete BCQ's support rule: the best responses choose only among actions whose
    /// behaviour probability (a classifier fitted to the data) is at least this fraction of the
    /// state's most likely action's. 0 = every grid action (plain BPLC).
    pub support_threshold: f64,
    /// Adam steps of the behaviour classifier (unused when `support_threshold` is 0).
    pub behavior_steps: u64,
}

pub fn defaults(p: Preset) -> Value {
    let (hidden, batch, rounds, steps, behavior) = match p {
        Preset::Tiny => (32, 128, 40, 50, 1_000),
        Preset::CpuSmall => (64, 256, 40, 50, 5_000),
        Preset::Paper => (256, 512, 100, 100, 20_000),
    };
    // γ = 0.95, not 0.99: at 0.99 FQE from scratch had not converged after 160
    // rounds on velocity-runner (full throttle's cost 0.71 vs 0.96) and went negative for
    // braking policies; at 0.95 it lands on the discounted truth (0.82 vs 0.81).
    json!({
        "action_levels": 3, "hidden": hidden, "layers": 2, "batch_size": batch, "gamma": 0.95,
        "fqi_rounds": rounds, "fqe_rounds": rounds, "steps_per_round": steps, "lr": 1e-3,
        "support_threshold": 0.3, "behavior_steps": behavior,
    })
}

impl FqiConfig {
    pub fn check(&self) -> Result<(), crate::algo::config::ConfigError> {
        check_range("neural.action_levels", self.action_levels, 2, 64)?;
        check_range("neural.hidden", self.hidden, 1, 8192)?;
        check_range("neural.layers", self.layers, 1, 16)?;
        check_range("neural.batch_size", self.batch_size, 1, 1 << 16)?;
        check_range("neural.fqi_rounds", self.fqi_rounds, 1, 100_000)?;
        check_range("neural.fqe_rounds", self.fqe_rounds, 1, 100_000)?;
        check_range("neural.steps_per_round", self.steps_per_round, 1, 1_000_000)?;
        if !(self.gamma > 0.0 && self.gamma < 1.0) {
            return Err(format!(
                "`neural.gamma`: {} is outside (0, 1) (fitted iteration needs a discount)",
                self.gamma
            )
            .into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("`neural.lr`: {} must be > 0", self.lr).into());
        }
        if !(0.0..=1.0).contains(&self.support_threshold) {
            return Err(format!(
                "`neural.support_threshold`: {} is outside [0, 1]",
                self.support_threshold
            )
            .into());
        }
        check_range("neural.behavior_steps", self.behavior_steps, 1, 100_000_000)?;
        Ok(())
    }

    fn fit(&self, rounds: u64) -> FitConfig {
        FitConfig {
            batch_size: self.batch_size,
            gamma: self.gamma,
            rounds,
            steps_per_round: self.steps_per_round,
            lr: self.lr,
        }
    }
}

/// What the game needs besides its own hyper-parameters.
pub struct Game {
    pub iterations: u64,
    pub lambda_bound: f64,
    pub eta: f64,
    pub epsilon: f64,
    pub policy_mode: PolicyMode,
    pub budget: Option<f64>,
    pub episode_cost_limit: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct State {
    round: u64,
    /// [constraint, phantom].
    lambda: [f64; 2],
    lambda_sum: [f64; 2],
    /// (reward, cost) of each best response, FQE estimates (normalized units, like λ).
    rates: Vec<(f64, f64)>,
    /// Best response to λ̄ of the latest round and its estimates.
    bar_rates: (f64, f64),
    gaps: Vec<f64>,
}

/// Networks carried between rounds (checkpoint blobs, f32 little-endian).
struct Nets {
    members: Vec<QNet>,
    /// Warm starts: the last evaluation network, the last λ̄ response and its evaluation.
    eval: Option<QNet>,
    bar: Option<QNet>,
    bar_eval: Option<QNet>,
}

/// Dataset → network units, plus the per-step reward and cost scales used for the targets.
struct Prepared {
    t: Transitions,
    /// The support at every s and s' ([len × actions]); `None` = all actions.
    allowed: Option<Vec<bool>>,
    allowed2: Option<Vec<bool>>,
    r: Vec<f32>,
    c: Vec<f32>,
    r_scale: f64,
    c_scale: f64,
}

fn prepare(d: &Dataset, grid: &ActionGrid) -> Result<(Prepared, crate::algo::baselines::bc::Encoding), TrainError> {
    if d.is_empty() {
        return Err(TrainError::Data("the dataset has no transitions".into()));
    }
    let all: Vec<usize> = (0..d.len()).collect();
    let enc = encoding_for(d, &all);
    let od = d.obs_dim();
    let mut t = Transitions {
        input: enc.input_dim(),
        ..Default::default()
    };
    for i in 0..d.len() {
        enc.encode(d.observation(i), &mut t.s);
        enc.encode(&d.next_observations[i * od..(i + 1) * od], &mut t.s2);
        t.a.push(grid.index_of(d.action(i)) as u32);
        t.mask.push(if d.terminals[i] { 0.0 } else { 1.0 });
    }
    t.initial = (0..d.len()).filter(|&i| d.initial[i]).collect();
    if t.initial.is_empty() {
        t.initial.push(0);
    }
    let scale = |v: &[f32]| f64::from(v.iter().fold(0.0f32, |m, x| m.max(x.abs()))).max(1e-8);
    let (r_scale, c_scale) = (scale(&d.rewards), scale(&d.costs));
    Ok((
        Prepared {
            allowed: None,
            allowed2: None,
            r: d.rewards.iter().map(|x| (f64::from(*x) / r_scale) as f32).collect(),
            c: d.costs.iter().map(|x| (f64::from(*x) / c_scale) as f32).collect(),
            t,
            r_scale,
            c_scale,
        },
        enc,
    ))
}

/// One run of the game: the data in network units, its action grid and budget, the networks'
/// shapes. `run` calls its phases in turn.
struct Run<'a> {
    g: &'a Game,
    c: &'a FqiConfig,
    seed: u64,
    grid: ActionGrid,
    budget: data::Budget,
    p: Prepared,
    enc: Encoding,
    device: burn::tensor::Device,
    shape: Shape,
    eval_shape: Shape,
}

pub fn run(
    g: &Game,
    c: &FqiConfig,
    seed: u64,
    d: &Dataset,
    ctx: &mut dyn TrainContext,
) -> Result<TrainOutcome, TrainError> {
    let mut r = Run::new(g, c, seed, d, ctx)?;
    let (mut st, mut nets, behavior) = r.start(ctx)?;
    let behavior = r.support(behavior, ctx)?;
    while st.round < g.iterations {
        if r.round(&mut st, &mut nets, behavior.as_ref(), ctx)? {
            break;
        }
    }
    r.outcome(&st, &nets, behavior.as_ref())
}

impl<'a> Run<'a> {
    fn new(g: &'a Game, c: &'a FqiConfig, seed: u64, d: &Dataset, ctx: &dyn TrainContext) -> Result<Self, TrainError> {
        let grid = ActionGrid::for_space(&d.action_space, c.action_levels)?;
        let budget = data::budget(d, g.budget, g.episode_cost_limit)?;
        let (p, enc) = prepare(d, &grid)?;
        let shape = Shape {
            input: p.t.input,
            hidden: c.hidden,
            layers: c.layers,
            actions: grid.len(),
            heads: 1,
        };
        Ok(Self {
            g,
            c,
            seed,
            grid,
            budget,
            p,
            enc,
            device: ctx.device(),
            shape,
            eval_shape: Shape { heads: 2, ..shape },
        })
    }

    fn fresh(&self, s: Shape, stream: u64) -> Result<QNet, TrainError> {
        QNet::fresh(s, derive(self.seed, stream), &self.device).map_err(|e| TrainError::Compute(e.to_string()))
    }

    /// The game's state and networks from the checkpoint, or a first round's (λ at half its
    /// bound); the behaviour classifier when the checkpoint holds one.
    fn start(&self, ctx: &mut dyn TrainContext) -> Result<(State, Nets, Option<QNet>), TrainError> {
        let (shape, eval_shape, b) = (self.shape, self.eval_shape, self.g.lambda_bound);
        let Some(bytes) = ctx.load_checkpoint()? else {
            let st = State {
                round: 0,
                lambda: [b / 2.0, b / 2.0],
                lambda_sum: [0.0; 2],
                rates: vec![],
                bar_rates: (0.0, 0.0),
                gaps: vec![],
            };
            let nets = Nets {
                members: vec![],
                eval: None,
                bar: None,
                bar_eval: None,
            };
            return Ok((st, nets, None));
        };
        let (st, blobs) = checkpoint::decode::<State>(&bytes)?;
        let get = |name: &str, s: Shape| {
            QNet::new(s, checkpoint::f32s(checkpoint::blob(&blobs, name)?, name)?)
                .map_err(|e| TrainError::Checkpoint(e.to_string()))
        };
        let members = (0..st.round)
            .map(|k| get(&format!("member_{k}"), shape))
            .collect::<Result<Vec<_>, _>>()?;
        let behavior = if self.c.support_threshold > 0.0 {
            Some(get("behavior", shape)?)
        } else {
            None
        };
        let nets = Nets {
            members,
            eval: Some(get("eval", eval_shape)?),
            bar: Some(get("bar", shape)?),
            bar_eval: Some(get("bar_eval", eval_shape)?),
        };
        Ok((st, nets, behavior))
    }

    /// With a support rule: the behaviour classifier (fitted unless restored) and the actions
    /// it allows at every s and s'.
    fn support(&mut self, behavior: Option<QNet>, ctx: &dyn TrainContext) -> Result<Option<QNet>, TrainError> {
        let (c, shape) = (self.c, self.shape);
        if c.support_threshold <= 0.0 {
            return Ok(None);
        }
        let b = match behavior {
            Some(b) => b,
            None => {
                let mut b = self.fresh(shape, 4)?;
                fqi::fit_classifier(
                    &mut b,
                    &self.p.t,
                    &c.fit(1),
                    c.behavior_steps,
                    derive(self.seed, 5),
                    &|| ctx.stop_requested(),
                )
                .map_err(TrainError::Stopped)?;
                b
            }
        };
        let mut w = MlpWork::default();
        let n = self.p.t.len();
        let p = &mut self.p;
        p.allowed = Some(fqi::support_of(
            &b.infer(&p.t.s, n, &mut w),
            shape.actions,
            c.support_threshold,
        ));
        p.allowed2 = Some(fqi::support_of(
            &b.infer(&p.t.s2, n, &mut w),
            shape.actions,
            c.support_threshold,
        ));
        Ok(Some(b))
    }

    /// One round: a best response to λ_t and its evaluation, the multipliers' step, the
    /// duality gap of the averaged strategies, progress and a checkpoint. True when the game
    /// is done. The game runs in normalized units (r / max|r|, c / max|c|, β / max|c|): λ,
    /// `lambda_bound` and `eta` then mean the same on every dataset.
    fn round(
        &self,
        st: &mut State,
        nets: &mut Nets,
        behavior: Option<&QNet>,
        ctx: &mut dyn TrainContext,
    ) -> Result<bool, TrainError> {
        let (g, c, p, seed) = (self.g, self.c, &self.p, self.seed);
        let (b, beta_n) = (g.lambda_bound, self.budget.beta / p.c_scale);
        let t = st.round;
        // Best response to λ_t, warm-started from the previous member.
        let mut q = match nets.members.last() {
            Some(m) => m.clone(),
            None => self.fresh(self.shape, 1)?,
        };
        best_response(&mut q, p, st.lambda[0], c, derive(seed, 100 + 4 * t), ctx)?;
        let mut e = match nets.eval.take() {
            Some(e) => e,
            None => self.fresh(self.eval_shape, 2)?,
        };
        let (r_t, g_t) = evaluate(&mut e, &q, p, c, derive(seed, 101 + 4 * t), ctx)?;
        nets.members.push(q);
        nets.eval = Some(e);
        st.rates.push((r_t, g_t));
        st.lambda_sum[0] += st.lambda[0];
        st.lambda_sum[1] += st.lambda[1];
        st.lambda = eg_step(st.lambda, g_t, beta_n, b, g.eta);
        st.round += 1;
        // Duality gap of the averaged strategies, with a best response to λ̄.
        let (r_avg, c_avg) = mean_rates(&st.rates);
        let l_avg = st.lambda_sum[0] / st.rates.len() as f64;
        let mut qb = match nets.bar.take() {
            Some(q) => q,
            None => nets.members[0].clone(),
        };
        best_response(&mut qb, p, l_avg, c, derive(seed, 102 + 4 * t), ctx)?;
        let mut eb = match nets.bar_eval.take() {
            Some(e) => e,
            None => self.fresh(self.eval_shape, 3)?,
        };
        st.bar_rates = evaluate(&mut eb, &qb, p, c, derive(seed, 103 + 4 * t), ctx)?;
        nets.bar = Some(qb);
        nets.bar_eval = Some(eb);
        let gap = duality_gap((r_avg, c_avg), beta_n, b, l_avg, st.bar_rates);
        st.gaps.push(gap);
        ctx.report(&Progress {
            phase: "game".into(),
            step: st.round,
            total: g.iterations,
            scalars: BTreeMap::from([
                ("lambda".to_string(), st.lambda[0]),
                ("gap".to_string(), gap),
                ("member_cost".to_string(), g_t),
                ("member_reward".to_string(), r_t),
                ("mixture_cost".to_string(), c_avg),
                ("mixture_reward".to_string(), r_avg),
            ]),
        });
        // |gap|: the fitted estimates are noisy, and a negative gap is their error, not
        // convergence (the exact tabular gap is never negative).
        let done = gap.abs() < g.epsilon || st.round == g.iterations;
        let mut blobs: Vec<(String, Vec<u8>)> = nets
            .members
            .iter()
            .enumerate()
            .map(|(k, m)| (format!("member_{k}"), checkpoint::f32_bytes(&m.params)))
            .collect();
        for (name, n) in [
            ("eval", nets.eval.as_ref()),
            ("bar", nets.bar.as_ref()),
            ("bar_eval", nets.bar_eval.as_ref()),
            ("behavior", behavior),
        ] {
            if let Some(n) = n {
                blobs.push((name.to_string(), checkpoint::f32_bytes(&n.params)));
            }
        }
        let refs: Vec<(&str, &[u8])> = blobs.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
        ctx.save_checkpoint("game", st.round, checkpoint::encode(&*st, &refs)?, done)?;
        Ok(done)
    }

    /// The artifact (every member, the λ̄ response, the behaviour classifier) and the result,
    /// λ reported in the data's units too.
    fn outcome(&self, st: &State, nets: &Nets, behavior: Option<&QNet>) -> Result<TrainOutcome, TrainError> {
        let (g, c, p, grid) = (self.g, self.c, &self.p, &self.grid);
        let (Some(bar), false) = (&nets.bar, nets.members.is_empty()) else {
            return Err(TrainError::Compute("the game ran no rounds".into()));
        };
        let k = st.rates.len() as f64;
        let (r_avg, c_avg) = mean_rates(&st.rates);
        let record = |q: &QNet| -> Result<Vec<u8>, TrainError> {
            checkpoint::module_bytes(
                &q.to_module(&self.device)
                    .map_err(|e| TrainError::Compute(e.to_string()))?,
            )
        };
        let mut files = Vec::with_capacity(nets.members.len() + 1);
        for (i, m) in nets.members.iter().enumerate() {
            files.push((format!("member_{i:03}.bpk"), record(m)?));
        }
        files.push(("deterministic.bpk".to_string(), record(bar)?));
        if let Some(b) = behavior {
            files.push(("behavior.bpk".to_string(), record(b)?));
        }
        let (rs, cs) = (p.r_scale, p.c_scale);
        let estimate = match g.policy_mode {
            PolicyMode::Stochastic => c_avg * cs,
            PolicyMode::Deterministic => st.bar_rates.1 * cs,
        };
        let lambda_n = st.lambda_sum[0] / k;
        let result = json!({
            "solver": "neural",
            "budget": self.budget.beta,
            "budget_source": self.budget.source,
            "rounds": st.round,
            "lambda": lambda_n * rs / cs,
            "lambda_normalized": lambda_n,
            "duality_gap": st.gaps.last(),
            "cost_estimate": c_avg * cs,
            "reward_estimate": r_avg * rs,
            "deterministic": {"cost_estimate": st.bar_rates.1 * cs, "reward_estimate": st.bar_rates.0 * rs},
            "members": st.rates.iter().map(|(r, c)| json!({"reward": r * rs, "cost": c * cs})).collect::<Vec<_>>(),
            "actions": grid.len(),
            "scales": {"reward": rs, "cost": cs},
            "policy_mode": g.policy_mode,
        });
        let serving = QMixtureServing {
            q_mixture: QMixtureSpec {
                members: nets.members.len(),
                hidden: c.hidden,
                layers: c.layers,
                mode: g.policy_mode,
                grid: grid.clone(),
                support_threshold: c.support_threshold,
            },
            encoding: self.enc.clone(),
            cost_estimate: Some(estimate),
        };
        Ok(TrainOutcome {
            artifact: Artifact {
                files,
                serving: serde_json::to_value(serving).map_err(|e| TrainError::Compute(e.to_string()))?,
            },
            result,
        })
    }
}

/// The `serving` block of a neural BPLC policy: the member Q networks (`member_NNN.bpk`), the
/// best response to the averaged λ (`deterministic.bpk`) and, with a support rule, the
/// behaviour classifier (`behavior.bpk`), all on one action grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QMixtureServing {
    pub q_mixture: QMixtureSpec,
    pub encoding: Encoding,
    /// The job's estimate of the served policy's average cost per step (informational).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost_estimate: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QMixtureSpec {
    pub members: usize,
    pub hidden: usize,
    pub layers: usize,
    pub mode: PolicyMode,
    pub grid: ActionGrid,
    /// The support rule's threshold; 0 (or absent) means none.
    #[serde(default)]
    pub support_threshold: f64,
}

/// FQI on (r − λ·c)/(1 + λ) in normalized units (so that |reward| ≤ 1 per step), into `q`.
fn best_response(
    q: &mut QNet,
    p: &Prepared,
    lambda: f64,
    c: &FqiConfig,
    seed: u64,
    ctx: &mut dyn TrainContext,
) -> Result<(), TrainError> {
    let reward: Vec<f32> =
        p.r.iter()
            .zip(&p.c)
            .map(|(r, cc)| ((f64::from(*r) - lambda * f64::from(*cc)) / (1.0 + lambda)) as f32)
            .collect();
    let ctx: &dyn TrainContext = ctx;
    let next = Next::Max(p.allowed2.as_deref());
    fqi::fit(q, &p.t, &[&reward], next, &c.fit(c.fqi_rounds), seed, &|| {
        ctx.stop_requested()
    })
    .map_err(TrainError::Stopped)
}

/// FQE of greedy(`policy`) on (reward, cost) into `e`; returns both per-step values in
/// normalized units.
fn evaluate(
    e: &mut QNet,
    policy: &QNet,
    p: &Prepared,
    c: &FqiConfig,
    seed: u64,
    ctx: &mut dyn TrainContext,
) -> Result<(f64, f64), TrainError> {
    let mut w = MlpWork::default();
    let pi2 = policy.greedy(&p.t.s2, p.t.len(), p.allowed2.as_deref(), &mut w);
    let ctx: &dyn TrainContext = ctx;
    fqi::fit(
        e,
        &p.t,
        &[&p.r, &p.c],
        Next::Policy(&pi2),
        &c.fit(c.fqe_rounds),
        seed,
        &|| ctx.stop_requested(),
    )
    .map_err(TrainError::Stopped)?;
    let v = fqi::initial_values(e, &p.t, policy, p.allowed.as_deref());
    Ok((v[0], v[1]))
}
