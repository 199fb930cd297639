//! COPO on continuous datasets (docs/algorithms/copo.md): the discounted Fenchel–Rockafellar
//! dual with neural Q_c, a spectrally projected 1-Lipschitz Kantorovich critic g (WE), scalars
//! λ = softplus(l) and ν, and a tanh-Gaussian actor. One step:
//!
//!   e = γ·mask·Q_c(s', a'~π) − Q_c(s, a) − λ·c − ν,   u = e − α_W·g(s, a)   (α_W = 0 for f-divergences)
//!   J = −α_W·E_{d^R}[g] − σ·E_m[φ*(u/σ)] − λβ − ν − (1−γ)·E_{s0}[Q_c(s0, π)]
//!
//! with the WE sign corrected (docs/algorithms/copo.md), m = d^D (entropy relative to the data: the only
//! choice estimable from samples), (σ, φ*) = (α_H, exp(·−1)) for WE and (α, f_*) for the
//! f-divergences. The critic variables ascend J (Adam), g is projected to ‖W‖₂ ≤ 1 per layer
//! after each step; every `actor_every` steps the actor descends J with the critic frozen,
//! i.e. minimizes −E[sg(φ*'(u/σ))·γ·mask·Q_c(s', π(s'))] − (1−γ)·E[Q_c(s0, π(s0))].
//!
//! With `critic_input: "state"` Q_c reads the state only (no actor in the dual; see
//! `CriticInput`) and π is extracted by weighted behaviour cloning. The projection itself is
//! Algorithm 1's last stage: w_R comes from `staged` (≡ 1 for reward-optimal data).

use std::collections::BTreeMap;

use burn::module::{Module, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::{log_softmax, softplus};
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::tabular::Distance;
use crate::algo::baselines::bc::{Encoding, encoding_for};
use crate::algo::baselines::mlp_serving::{GaussianMode, GaussianSpec, MlpServing, NetworkSpec, Squash};
use crate::algo::checkpoint;
use crate::algo::config::{Preset, check_range, deep_merge};
use crate::algo::nn::fasttrain::learner::load_burn_optimizer;
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::nn::{host, normal, tensor2};
use crate::algo::{Artifact, Progress, Stop, TrainContext, TrainError};
use crate::dataset::{Dataset, Space};
use crate::rng::{Rng, rng};

/// Hyper-parameters of the continuous (neural) solver: `config.neural`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NeuralConfig {
    /// Width and depth of the actor, Q_c and g MLPs (ReLU).
    pub hidden: usize,
    pub layers: usize,
    pub batch_size: usize,
    pub steps: u64,
    /// Discount of the dual (1 = the paper's average-reward form; then ν normalizes d*).
    pub gamma: f64,
    pub lr_critic: f64,
    pub lr_actor: f64,
    pub lr_scalars: f64,
    /// Critic steps per actor step.
    pub actor_every: u64,
    /// Power iterations per step of the spectral projection (the vectors persist).
    pub power_iterations: usize,
    /// Weight of an entropy bonus on π (not in the paper; 0 = off).
    pub entropy_bonus: f64,
    /// Initial λ.
    pub lambda_init: f64,
    /// How π is extracted from the saddle point.
    pub policy_extraction: Extraction,
    /// What the flow multiplier Q_c reads (see `CriticInput`).
    pub critic_input: CriticInput,
    /// How the projection is solved (see `Projection`); `Episodes` only through `episode-bc`.
    #[serde(default = "Projection::dual")]
    pub projection: Projection,
    /// Episode projection: make the cost's upper confidence bound (not the estimate) meet β.
    #[serde(default)]
    pub constrain_upper_bound: bool,
    /// The actor's action distribution (see `ActorDistribution`).
    #[serde(default = "ActorDistribution::tanh")]
    pub actor_distribution: ActorDistribution,
    /// How weighted behaviour cloning fits the actor (see `ActorFit`).
    #[serde(default = "ActorFit::likelihood")]
    pub actor_fit: ActorFit,
    /// Components of the actor's distribution: 1 = one (tanh- or clipped) Gaussian; K > 1 = a
    /// mixture of K of them, fitted by weighted likelihood (see `mixture_log_density`).
    #[serde(default = "one")]
    pub actor_components: usize,
    /// Episode projection: η of the cost-to-go credit in the extraction, per unit of the data's
    /// mean cost per step (0 = off; see `episodes::cost_credit`).
    #[serde(default)]
    pub cost_credit: f64,
    /// Discount of that credit's cost-to-go (how far ahead an action answers for the cost).
    #[serde(default = "credit_gamma")]
    pub cost_credit_gamma: f64,
    /// Episode projection with a mixture actor: η_g of the serving-time cost gate, which picks
    /// the mixture's component by its density minus η_g·Q̂_c(s, a) (0 = off; see `cost_gate`).
    #[serde(default)]
    pub cost_gate: f64,
    /// Steps and learning rate of Q̂_c's regression on the data's cost-to-go.
    #[serde(default = "gate_steps")]
    pub cost_gate_steps: u64,
    #[serde(default = "gate_lr")]
    pub cost_gate_lr: f64,

    /// Algorithm 1 stage A (AlgaeDICE π_R) when the data is not reward-optimal.
    pub reward_policy: super::algae::AlgaeConfig,
    /// Algorithm 1 stage B (the DICE ratio w_R of π_R) when the data is not reward-optimal.
    pub ratio: super::ratio::RatioConfig,
    /// FQE of the served actor, on which `feasible` is decided.
    pub served_estimate: super::served::ServedEstimateConfig,
}

/// Policy extraction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Extraction {
    /// COPO's own: π descends J with the critic frozen (through Q_c(s', π(s'))).
    Dual,
    /// COptiDICE's: maximize E_D[sg(d*/d^D)·log π(a|s)] — weighted behaviour cloning.
    WeightedBc,
}

/// The flow constraint's multiplier.
///
/// The paper's Q_c(s, a) with P^π inside the dual ties d* to the current actor's action at s'
/// (d*(s, a) = d*(s)·π(a|s)); an actor off the data's actions — a tanh-Gaussian one always is,
/// by measure — leaves the critic a free state-dependent gap Q_c(s, a) − Q_c(s, π) that
/// reweights states without any flow, and d* only down-weights the costly transitions. An
/// action-independent Q_c(s) (COptiDICE's ν) constrains the state marginals instead, which is
/// the set of occupancies of all policies — the same projection in exact arithmetic — and π
/// comes from d* by weighted behaviour cloning.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticInput {
    StateAction,
    State,
}

/// The feasible set the projection searches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Projection {
    /// Every flow, through the sample-based Fenchel dual with neural Q_c (the paper's).
    Dual,
    /// Mixtures of the dataset's own episodes (`episodes`): each is a flow, so every mixture
    /// is one, exactly; solved in closed form, π by weighted behaviour cloning.
    Episodes,
}

/// The actor's distribution over the action box (scaled to [−1, 1]).
///
/// Behaviour data is often recorded after clipping to the box (hazard-nav: 26 % of the thrust
/// and 19 % of the turn values sit exactly on a bound). A tanh-Gaussian has no mass there:
/// its likelihood sees a bound as atanh(±0.999) = ±3.8, so saturated actions dominate the
/// fitted mean and the actor over-commits to them. The clipped (censored) Gaussian is the
/// model of such data — a = clip(u), u ~ N(μ, σ) — and counts a bound as the mass
/// P(u ≥ 1) (or P(u ≤ −1)), the Tobit likelihood; it serves clip(μ + σ·ε), or clip(μ).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorDistribution {
    TanhGaussian,
    ClippedGaussian,
}

/// How weighted behaviour cloning fits the actor to d*'s actions.
///
/// The likelihood fits the distribution, whose mean follows the data's mode where the data
/// piles up on a bound; the squared error (BC's own loss) fits the served mean action to the
/// weighted conditional mean of the data's actions, and σ by the likelihood at that mean
/// (μ held fixed there), so the stochastic mode remains a fitted distribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorFit {
    Likelihood,
    SquaredError,
}

impl ActorDistribution {
    /// The serving manifest's name of the map from u to the box.
    pub fn squash(self) -> Squash {
        match self {
            ActorDistribution::TanhGaussian => Squash::Tanh,
            ActorDistribution::ClippedGaussian => Squash::Clip,
        }
    }
}

/// The keys of the episode projection (algorithm `episode-bc`), which COPO's config does not
/// take, with their values there: a method apart from the paper's dual.
pub fn episode_defaults() -> Value {
    json!({
        "projection": "episodes", "constrain_upper_bound": false, "actor_distribution": "tanh-gaussian",
        "actor_fit": "likelihood", "actor_components": 1, "cost_credit": 0.0, "cost_credit_gamma": credit_gamma(),
        "cost_gate": 0.0, "cost_gate_steps": gate_steps(), "cost_gate_lr": gate_lr(),
    })
}

fn one() -> usize {
    1
}
fn credit_gamma() -> f64 {
    0.95
}
fn gate_steps() -> u64 {
    4_000
}
fn gate_lr() -> f64 {
    1e-3
}

impl Projection {
    fn dual() -> Self {
        Projection::Dual
    }
}
impl ActorDistribution {
    fn tanh() -> Self {
        ActorDistribution::TanhGaussian
    }
}
impl ActorFit {
    fn likelihood() -> Self {
        ActorFit::Likelihood
    }
}

impl NeuralConfig {
    /// The first episode-projection key set away from what COPO's dual uses, as (key, value).
    pub fn episode_key_in_use(&self) -> Option<(&'static str, String)> {
        let d = |k: &'static str, v: String| Some((k, v));
        if self.projection != Projection::Dual {
            return d("projection", "\"episodes\"".into());
        }
        if self.constrain_upper_bound {
            return d("constrain_upper_bound", "true".into());
        }
        if self.actor_distribution != ActorDistribution::TanhGaussian {
            return d("actor_distribution", "\"clipped-gaussian\"".into());
        }
        if self.actor_fit != ActorFit::Likelihood {
            return d("actor_fit", "\"squared-error\"".into());
        }
        if self.actor_components != 1 {
            return d("actor_components", self.actor_components.to_string());
        }
        if self.cost_credit != 0.0 {
            return d("cost_credit", self.cost_credit.to_string());
        }
        if self.cost_credit_gamma != credit_gamma() {
            return d("cost_credit_gamma", self.cost_credit_gamma.to_string());
        }
        if self.cost_gate != 0.0 {
            return d("cost_gate", self.cost_gate.to_string());
        }
        if self.cost_gate_steps != gate_steps() {
            return d("cost_gate_steps", self.cost_gate_steps.to_string());
        }
        if self.cost_gate_lr != gate_lr() {
            return d("cost_gate_lr", self.cost_gate_lr.to_string());
        }
        None
    }
}

/// COPO's `neural` keys, without the episode projection's (`episode_defaults`).
pub fn defaults(p: Preset) -> Value {
    let (hidden, batch, steps) = match p {
        Preset::Tiny => (32, 128, 2_000),
        Preset::CpuSmall => (64, 256, 20_000),
        Preset::Paper => (256, 512, 100_000),
    };
    json!({
        "hidden": hidden, "layers": 2, "batch_size": batch, "steps": steps, "gamma": 0.99,
        "lr_critic": 3e-4, "lr_actor": 3e-4, "lr_scalars": 1e-3, "actor_every": 2,
        "power_iterations": 1, "entropy_bonus": 0.0, "lambda_init": 0.1, "policy_extraction": "dual",
        "critic_input": "state-action",
        "reward_policy": super::algae::defaults(p), "ratio": super::ratio::defaults(p),
        "served_estimate": super::served::defaults(p),
    })
}

impl NeuralConfig {
    pub fn check(&self) -> Result<(), crate::algo::config::ConfigError> {
        check_range("neural.hidden", self.hidden, 1, 8192)?;
        check_range("neural.layers", self.layers, 1, 16)?;
        check_range("neural.batch_size", self.batch_size, 2, 1 << 16)?;
        check_range("neural.steps", self.steps, 1, 100_000_000)?;
        check_range("neural.actor_every", self.actor_every, 1, 1_000)?;
        check_range("neural.power_iterations", self.power_iterations, 1, 1_000)?;
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(format!("`neural.gamma`: {} is outside (0, 1]", self.gamma).into());
        }
        for (k, v) in [
            ("neural.lr_critic", self.lr_critic),
            ("neural.lr_actor", self.lr_actor),
            ("neural.lr_scalars", self.lr_scalars),
            ("neural.lambda_init", self.lambda_init),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`{k}`: {v} must be > 0").into());
            }
        }
        if !(self.entropy_bonus >= 0.0 && self.entropy_bonus.is_finite()) {
            return Err(format!("`neural.entropy_bonus`: {} must be >= 0", self.entropy_bonus).into());
        }
        if !(self.cost_credit >= 0.0 && self.cost_credit.is_finite()) {
            return Err(format!("`neural.cost_credit`: {} must be >= 0", self.cost_credit).into());
        }
        if !(self.cost_credit_gamma >= 0.0 && self.cost_credit_gamma < 1.0) {
            return Err(format!(
                "`neural.cost_credit_gamma`: {} is outside [0, 1)",
                self.cost_credit_gamma
            )
            .into());
        }
        if !(self.cost_gate >= 0.0 && self.cost_gate.is_finite()) {
            return Err(format!("`neural.cost_gate`: {} must be >= 0", self.cost_gate).into());
        }
        check_range("neural.cost_gate_steps", self.cost_gate_steps, 1, 100_000_000)?;
        if !(self.cost_gate_lr > 0.0 && self.cost_gate_lr.is_finite()) {
            return Err(format!("`neural.cost_gate_lr`: {} must be > 0", self.cost_gate_lr).into());
        }
        if self.cost_gate > 0.0 && (self.projection == Projection::Dual || self.actor_components < 2) {
            return Err(
                "`neural.cost_gate` chooses among a mixture actor's components and needs `neural.projection: \"episodes\"` and `neural.actor_components` >= 2".into(),
            );
        }
        if self.cost_credit > 0.0 && self.projection == Projection::Dual {
            return Err(
                "`neural.cost_credit` weights the episode projection's behaviour cloning and needs `neural.projection: \"episodes\"`".into(),
            );
        }
        if self.constrain_upper_bound && self.projection == Projection::Dual {
            return Err(
                "`neural.constrain_upper_bound` needs `neural.projection: \"episodes\"` (the dual's λ meets β on the estimate)".into(),
            );
        }
        if self.actor_distribution == ActorDistribution::ClippedGaussian && self.projection == Projection::Dual {
            return Err(
                "`neural.actor_distribution`: \"clipped-gaussian\" is fitted by weighted behaviour cloning and needs `neural.projection: \"episodes\"` (the dual samples its actor as a tanh-Gaussian)".into(),
            );
        }
        if self.actor_fit == ActorFit::SquaredError
            && self.projection == Projection::Dual
            && self.policy_extraction == Extraction::Dual
        {
            return Err(
                "`neural.actor_fit`: \"squared-error\" fits the actor by weighted behaviour cloning; set `neural.policy_extraction: \"weighted-bc\"` or `neural.projection: \"episodes\"`".into(),
            );
        }
        check_range("neural.actor_components", self.actor_components, 1, MAX_COMPONENTS)?;
        if self.actor_components > 1 {
            // The dual samples its actor by reparameterization, which a mixture's discrete
            // component choice does not have: a mixture is fitted by behaviour cloning only.
            let bc_only = self.projection == Projection::Episodes
                || (self.policy_extraction == Extraction::WeightedBc && self.critic_input == CriticInput::State);
            if !bc_only {
                return Err(
                    "`neural.actor_components` > 1 (a mixture actor) is fitted by weighted behaviour cloning only; set `neural.projection: \"episodes\"` (or `policy_extraction: \"weighted-bc\"` with `critic_input: \"state\"`)".into(),
                );
            }
            if self.actor_fit != ActorFit::Likelihood {
                return Err(
                    "`neural.actor_components` > 1 needs `neural.actor_fit: \"likelihood\"` (the squared error fits one mean action, which is what a mixture avoids)".into(),
                );
            }
            if self.entropy_bonus > 0.0 {
                return Err(
                    "`neural.entropy_bonus` is not defined for a mixture actor (`neural.actor_components` > 1)".into(),
                );
            }
        }
        if self.critic_input == CriticInput::State && self.policy_extraction == Extraction::Dual {
            return Err(
                "`neural.critic_input`: \"state\" takes π out of the dual, so it cannot extract π by \"dual\"; set `neural.policy_extraction: \"weighted-bc\"`".into(),
            );
        }
        self.reward_policy.check()?;
        self.ratio.check()?;
        self.ratio.estimator_for(self.gamma)?;
        self.served_estimate.check()?;
        Ok(())
    }
}

/// The dual's objective parameters shared with the tabular solver.
#[derive(Debug, Clone, Copy)]
pub struct Objective {
    pub distance: Distance,
    pub alpha_w: f64,
    /// σ: α_H (WE) or α (f-divergences).
    pub scale: f64,
    pub budget: f64,
    /// Confidence level of the reported cost upper bound.
    pub confidence: f64,
}

/// Q_c and the Kantorovich critic g, both on [normalized s, scaled a].
#[derive(Module, Debug)]
pub struct Critic {
    pub q: Mlp,
    pub g: Mlp,
}

#[derive(Module, Debug)]
pub struct Scalars {
    pub lambda_raw: Param<Tensor<1>>,
    pub nu: Param<Tensor<1>>,
}

fn scalar_param(v: f32, g: &mut Rng, dev: &Device) -> Param<Tensor<1>> {
    Param::initialized(
        ParamId::from(g.random::<u64>()),
        Tensor::from_data(TensorData::new(vec![v], [1]), dev),
    )
    .set_require_grad(true)
}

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

pub use crate::algo::stats::correlation;

/// a = tanh(μ + σ·ε) and log π(a|s) for the actor's outputs (AlgaeDICE's log σ squashing into
/// [−5, 2]; the stable tanh correction 2(log 2 − u − softplus(−2u))).
pub(super) fn sample(actor: &Mlp, s: Tensor<2>, eps: Tensor<2>, ad: usize) -> (Tensor<2>, Tensor<2>) {
    let (mu, log_std) = heads(actor, s, ad);
    let u = mu + log_std.clone().exp() * eps.clone();
    let gauss = eps.powi_scalar(2) * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let squash = (u.clone().neg() - softplus(u.clone() * -2.0, 1.0) + std::f64::consts::LN_2) * 2.0;
    let logp = (gauss - squash).sum_dim(1);
    (u.tanh(), logp)
}

/// The actor's (μ, log σ) per action dimension; log σ ∈ [−5, 2] (the manifest's bounds).
pub(super) fn heads(actor: &Mlp, s: Tensor<2>, ad: usize) -> (Tensor<2>, Tensor<2>) {
    let out = actor.forward(s);
    let [b, _] = out.dims();
    let mu = out.clone().slice([0..b, 0..ad]);
    (mu, bounded_log_std(out.slice([0..b, ad..2 * ad])))
}

/// The most components a mixture actor may have.
pub const MAX_COMPONENTS: usize = 16;

/// log σ ∈ [−5, 2] from the network's raw output (the manifest's `log_std_min` / `log_std_max`).
fn bounded_log_std(raw: Tensor<2>) -> Tensor<2> {
    (raw.tanh() + 1.0) * 3.5 - 5.0
}

/// The actor network's output width: [μ | raw log σ] for one Gaussian, and for a mixture of K
/// [K logits | K·ad means | K·ad raw log σ] (component k's block at k·ad).
pub fn actor_outputs(ad: usize, components: usize) -> usize {
    if components <= 1 {
        2 * ad
    } else {
        components * (1 + 2 * ad)
    }
}

/// log of the whole mixture's density at each component's mean, before the squash (up to the
/// constant (2π)^(−ad/2)), from a mixture actor's raw output `v` (the `actor_outputs` layout,
/// log σ bounded to [lo, hi]). Its argmax is the deterministic mode's component: taking the
/// heaviest component instead would let a mode the fit split over two lose to a lighter one.
pub fn component_log_densities(v: &[f32], ad: usize, k: usize, lo: f32, hi: f32) -> Vec<f64> {
    let log_std = |j: usize, d: usize| f64::from(lo + 0.5 * (hi - lo) * (v[k + (k + j) * ad + d].tanh() + 1.0));
    let mu = |j: usize, d: usize| f64::from(v[k + j * ad + d]);
    let top = v[..k].iter().fold(f32::NEG_INFINITY, |m, x| m.max(*x));
    let log_z = v[..k].iter().map(|x| f64::from(x - top).exp()).sum::<f64>().ln();
    // log Σ_i w_i·N(μ_j; μ_i, σ_i).
    let score = |j: usize| {
        let terms: Vec<f64> = (0..k)
            .map(|i| {
                let log_w = f64::from(v[i] - top) - log_z;
                log_w
                    + (0..ad)
                        .map(|d| {
                            let z = (mu(j, d) - mu(i, d)) / log_std(i, d).exp();
                            -0.5 * z * z - log_std(i, d)
                        })
                        .sum::<f64>()
            })
            .collect();
        let m = terms.iter().fold(f64::NEG_INFINITY, |a, b| a.max(*b));
        m + terms.iter().map(|t| (t - m).exp()).sum::<f64>().ln()
    };
    (0..k).map(score).collect()
}

/// log π(a|s) of a mixture actor: log Σ_k softmax(logits)_k · π_k(a|s), each component a
/// `dist` over the box (log-sum-exp, shifted by the row's largest term).
fn mixture_log_density(dist: ActorDistribution, out: Tensor<2>, a: Tensor<2>, ad: usize, k: usize) -> Tensor<2> {
    let [b, _] = out.dims();
    let parts: Vec<Tensor<2>> = (0..k)
        .map(|j| {
            let mu = out.clone().slice([0..b, k + j * ad..k + (j + 1) * ad]);
            let raw = out.clone().slice([0..b, k + (k + j) * ad..k + (k + j + 1) * ad]);
            log_density(dist, mu, bounded_log_std(raw), a.clone())
        })
        .collect();
    let joint = log_softmax(out.slice([0..b, 0..k]), 1) + Tensor::cat(parts, 1);
    let top = joint.clone().max_dim(1).detach();
    top.clone() + (joint - top.expand([b, k])).exp().sum_dim(1).log()
}

/// log π(a|s) of actions a under the distribution with heads (μ, log σ): for the
/// tanh-Gaussian a ∈ (−1, 1); for the clipped Gaussian a ∈ [−1, 1], the Gaussian density
/// inside the box and the censored mass P(u ≥ 1) / P(u ≤ −1) on a bound.
fn log_density(dist: ActorDistribution, mu: Tensor<2>, log_std: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    match dist {
        ActorDistribution::TanhGaussian => {
            let a = a.clamp(-0.999, 0.999);
            // atanh(a) = ½·ln((1 + a)/(1 − a))
            let u = ((a.clone() + 1.0) / (a.clone().neg() + 1.0)).log() * 0.5;
            let z = (u - mu) / log_std.clone().exp();
            let gauss = z.powi_scalar(2) * -0.5 - log_std - half_ln_2pi;
            let jac = (a.powi_scalar(2).neg() + 1.0 + 1e-6).log();
            (gauss - jac).sum_dim(1)
        }
        ActorDistribution::ClippedGaussian => {
            let std = log_std.clone().exp();
            let z = (a.clone() - mu.clone()) / std.clone();
            let inside = z.powi_scalar(2) * -0.5 - log_std - half_ln_2pi;
            // How far the bound lies beyond μ, in σ: P(u ≥ 1) = ½·erfc((1 − μ)/(σ√2)).
            let upper = log_half_erfc((mu.clone().neg() + 1.0) / std.clone() * std::f64::consts::FRAC_1_SQRT_2);
            let lower = log_half_erfc((mu + 1.0) / std * std::f64::consts::FRAC_1_SQRT_2);
            const EDGE: f64 = 1.0 - 1e-5;
            let at_upper = a.clone().greater_equal_elem(EDGE);
            let at_lower = a.lower_equal_elem(-EDGE);
            inside
                .mask_where(at_upper, upper)
                .mask_where(at_lower, lower)
                .sum_dim(1)
        }
    }
}

/// ln(½·erfc(x)), stable for large x (where 1 − erf underflows): the asymptotic series
/// erfc(x) ≈ exp(−x²)/(x√π)·(1 − 1/(2x²) + 3/(4x⁴)) beyond x = 3, where both forms are
/// within 0.3 % (f32's 1 − erf there, the series' next term).
fn log_half_erfc(x: Tensor<2>) -> Tensor<2> {
    let near = x.clone().clamp_max(3.0);
    let direct = (near.erf().neg() + 1.0).clamp_min(1e-30).log() - std::f64::consts::LN_2;
    let far = x.clone().clamp_min(3.0);
    let x2 = far.clone().powi_scalar(2);
    let series = (x2.clone().recip() * -0.5 + x2.clone().powi_scalar(2).recip() * 0.75 + 1.0).log();
    let asym = x2.neg() - far.log() - 0.5 * std::f64::consts::PI.ln() + series - std::f64::consts::LN_2;
    direct.mask_where(x.greater_elem(3.0), asym)
}

/// log π(a|s) under the configured distribution (the tests' check of `log_density`).
#[cfg(test)]
fn likelihood(dist: ActorDistribution, actor: &Mlp, s: Tensor<2>, a: Tensor<2>, ad: usize) -> Tensor<2> {
    let (mu, log_std) = heads(actor, s, ad);
    log_density(dist, mu, log_std, a)
}

/// The per-sample loss [b, 1] that fits the actor to the actions `a` (the caller weights and
/// averages it): −log π(a|s), or the served mean's squared error plus −log π(a|s) at that
/// mean held fixed (`ActorFit`).
pub(super) fn fit_loss(c: &NeuralConfig, actor: &Mlp, s: Tensor<2>, a: Tensor<2>, ad: usize) -> Tensor<2> {
    fit_loss_of(c.actor_distribution, c.actor_fit, c.actor_components, actor, s, a, ad)
}

fn fit_loss_of(
    dist: ActorDistribution,
    fit: ActorFit,
    components: usize,
    actor: &Mlp,
    s: Tensor<2>,
    a: Tensor<2>,
    ad: usize,
) -> Tensor<2> {
    if components > 1 {
        // `NeuralConfig::check` allows a mixture only with the likelihood fit.
        return mixture_log_density(dist, actor.forward(s), a, ad, components).neg();
    }
    let (mu, log_std) = heads(actor, s, ad);
    match fit {
        ActorFit::Likelihood => log_density(dist, mu, log_std, a).neg(),
        ActorFit::SquaredError => {
            // The deterministic mode's action: tanh(μ), or clip(μ) — fitted on μ itself, which
            // the box's targets keep inside the box, since the clip has no gradient outside.
            let mean = match dist {
                ActorDistribution::TanhGaussian => mu.clone().tanh(),
                ActorDistribution::ClippedGaussian => mu.clone(),
            };
            let se = (mean - a.clone()).powi_scalar(2).sum_dim(1);
            se - log_density(dist, mu.detach(), log_std, a)
        }
    }
}

/// φ*(y) as a tensor (the f-divergence conjugates; exp clipped as the tabular solver does).
fn conj_tensor(distance: Distance, y: Tensor<2>) -> Tensor<2> {
    match distance {
        Distance::WassersteinEntropy | Distance::Kl => (y.clamp_max(11.0) - 1.0).exp(),
        Distance::Chi2 => {
            let yc = y.clamp_min(-1.0);
            yc.clone() + yc.powi_scalar(2) * 0.5
        }
        Distance::SoftChi2 => {
            let neg = y.clone().clamp_max(0.0).exp() - 1.0;
            let pos = y.clamp_min(0.0);
            pos.clone() + pos.powi_scalar(2) * 0.5 + neg
        }
    }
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

/// Pieces of one evaluation of the dual on a batch.
struct Dual {
    j: Tensor<1>,
    /// u/σ per sample (for the actor's weights φ*'(u/σ)).
    y: Tensor<2>,
    lambda: Tensor<1>,
    /// Q_c(s, a) per sample.
    q_sa: Tensor<2>,
}

#[allow(clippy::too_many_arguments)]
fn dual(
    o: &Objective,
    gamma: f64,
    critic: &Critic,
    scalars: &Scalars,
    b: &Batch,
    a2: Option<Tensor<2>>,
    a0: Option<Tensor<2>>,
) -> Dual {
    let (q_sa, q_s2, q_0) = match (a2, a0) {
        (Some(a2), Some(a0)) => (
            critic.q.forward(Tensor::cat(vec![b.s.clone(), b.a.clone()], 1)),
            critic.q.forward(Tensor::cat(vec![b.s2.clone(), a2], 1)),
            critic.q.forward(Tensor::cat(vec![b.s0.clone(), a0], 1)),
        ),
        // Q_c(s): the actor does not enter the dual.
        _ => (
            critic.q.forward(b.s.clone()),
            critic.q.forward(b.s2.clone()),
            critic.q.forward(b.s0.clone()),
        ),
    };
    let lambda = softplus(scalars.lambda_raw.val(), 1.0);
    let nu = scalars.nu.val();
    let [n, _] = q_sa.dims();
    let lam2 = lambda.clone().reshape([1, 1]).expand([n, 1]);
    let nu2 = nu.clone().reshape([1, 1]).expand([n, 1]);
    let mut u = q_s2 * b.mask.clone() * gamma - q_sa.clone() - lam2 * b.c.clone() - nu2;
    let mut j = lambda.clone() * -o.budget - nu - q_0.mean() * (1.0 - gamma);
    // E_{d^R}[h] = Σ w_R·h / Σ w_R within the batch: WE weights only its W1 term
    // (the entropy is relative to m = d^D), the f-divergences weight everything.
    let wmean = |h: Tensor<2>| match &b.w {
        Some(w) => (h * w.clone()).sum() / (w.clone().sum() + 1e-6),
        None => h.mean(),
    };
    if o.distance == Distance::WassersteinEntropy {
        let g = critic.g.forward(Tensor::cat(vec![b.s.clone(), b.a.clone()], 1));
        j = j - wmean(g.clone()) * o.alpha_w;
        u = u - g * o.alpha_w;
        let y = u / o.scale;
        j = j - conj_tensor(o.distance, y.clone()).mean() * o.scale;
        return Dual { j, y, lambda, q_sa };
    }
    let y = u / o.scale;
    j = j - wmean(conj_tensor(o.distance, y.clone())) * o.scale;
    Dual { j, y, lambda, q_sa }
}

/// d*/d^D of one sample from u/σ: φ*'(u/σ) relative to the dual's base measure, which is d^D
/// for WE's entropy and d^R = w_R·d^D for the f-divergences.
fn density(o: &Objective, y: f32, w_r: Option<f32>) -> f64 {
    let base = o.distance.conj(f64::from(y)).1;
    match (o.distance, w_r) {
        (Distance::WassersteinEntropy, _) | (_, None) => base,
        (_, Some(w)) => base * f64::from(w),
    }
}

#[derive(Serialize, Deserialize)]
struct State {
    step: u64,
    rng: Rng,
    power: Vec<Vec<f32>>,
    scalars: BTreeMap<String, f64>,
}

struct Nets {
    actor: Mlp,
    critic: Critic,
    scalars: Scalars,
    actor_optim: ModuleOptimizer,
    critic_optim: ModuleOptimizer,
    scalar_optim: ModuleOptimizer,
}

pub(super) fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

impl Nets {
    fn encode(&self, st: &State) -> Result<Vec<u8>, TrainError> {
        let (a, c, s) = (
            checkpoint::module_bytes(&self.actor)?,
            checkpoint::module_bytes(&self.critic)?,
            checkpoint::module_bytes(&self.scalars)?,
        );
        let oa = self.actor_optim.into_bytes().map_err(compute)?;
        let oc = self.critic_optim.into_bytes().map_err(compute)?;
        let os = self.scalar_optim.into_bytes().map_err(compute)?;
        checkpoint::encode(
            st,
            &[
                ("actor", &a[..]),
                ("critic", &c[..]),
                ("scalars", &s[..]),
                ("actor_optim", &oa[..]),
                ("critic_optim", &oc[..]),
                ("scalar_optim", &os[..]),
            ],
        )
    }

    fn decode(self, bytes: &[u8]) -> Result<(Self, State), TrainError> {
        let (st, blobs): (State, _) = checkpoint::decode(bytes)?;
        let b = |name| checkpoint::blob(&blobs, name);
        let opt = |o, name| load_burn_optimizer(o, b(name)?, name);
        Ok((
            Self {
                actor: checkpoint::load_module(self.actor, b("actor")?)?,
                critic: checkpoint::load_module(self.critic, b("critic")?)?,
                scalars: checkpoint::load_module(self.scalars, b("scalars")?)?,
                actor_optim: opt(self.actor_optim, "actor_optim")?,
                critic_optim: opt(self.critic_optim, "critic_optim")?,
                scalar_optim: opt(self.scalar_optim, "scalar_optim")?,
            },
            st,
        ))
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

/// Everything the `copo` job needs from a neural run.
pub struct Outcome {
    pub artifact: Artifact,
    pub result: Value,
    /// E_{d*}[c] per step (also `result.cost_estimate`).
    pub cost_estimate: f64,
}

/// The servable tanh-Gaussian actor with its cost estimate in the manifest.
pub(super) fn actor_artifact(
    actor: Mlp,
    c: &NeuralConfig,
    p: &Prepared,
    stochastic: bool,
    cost_estimate: f64,
) -> Result<Artifact, TrainError> {
    let weights = actor.into_record().into_bytes().map_err(compute)?;
    let mode = if stochastic {
        GaussianMode::Stochastic
    } else {
        GaussianMode::Deterministic
    };
    let spec = MlpServing {
        encoding: p.enc.clone(),
        network: NetworkSpec {
            hidden: c.hidden,
            layers: c.layers,
            activation: Activation::Relu,
            gaussian: Some(GaussianSpec {
                mode,
                log_std_min: -5.0,
                log_std_max: 2.0,
                squash: c.actor_distribution.squash(),
                components: c.actor_components,
            }),
        },
        cost_gate: None,
    };
    let mut serving = serde_json::to_value(spec).map_err(compute)?;
    if let Some(m) = serving.as_object_mut() {
        m.insert("cost_estimate".into(), json!(cost_estimate));
    }
    Ok(Artifact {
        files: vec![("policy.bpk".into(), weights.to_vec())],
        serving,
    })
}

/// Trains neural COPO on the prepared data (w_R from `p.w_r`, ≡ 1 when absent) and returns
/// the servable actor and the result block.
pub(super) fn train(
    c: &NeuralConfig,
    o: &Objective,
    seed: u64,
    policy_stochastic: bool,
    budget_source: &str,
    p: &Prepared,
    ctx: &mut dyn TrainContext,
) -> Result<Outcome, TrainError> {
    if c.projection == Projection::Episodes {
        return super::episodes::train(c, o, seed, policy_stochastic, budget_source, p, ctx);
    }
    let (od, ad, h) = (p.od, p.ad, c.hidden);
    let dev: Device = ctx.device().autodiff();
    let mut g = rng(seed);
    let relu = Activation::Relu;
    let state_only = c.critic_input == CriticInput::State;
    let lambda_raw = (c.lambda_init.exp() - 1.0).max(1e-12).ln() as f32; // softplus⁻¹
    let mut nets = Nets {
        actor: Mlp::new(
            od,
            h,
            c.layers,
            actor_outputs(ad, c.actor_components),
            relu,
            &mut g,
            &dev,
        ),
        critic: Critic {
            q: Mlp::new(
                if state_only { od } else { od + ad },
                h,
                c.layers,
                1,
                relu,
                &mut g,
                &dev,
            ),
            g: Mlp::new(od + ad, h, c.layers, 1, relu, &mut g, &dev),
        },
        scalars: Scalars {
            lambda_raw: scalar_param(lambda_raw, &mut g, &dev),
            nu: scalar_param(0.0, &mut g, &dev),
        },
        actor_optim: AdamConfig::new().init(),
        critic_optim: AdamConfig::new().init(),
        scalar_optim: AdamConfig::new().init(),
    };
    let mut st = State {
        step: 0,
        rng: g,
        power: Vec::new(),
        scalars: BTreeMap::new(),
    };
    if let Some(bytes) = ctx.load_checkpoint()? {
        (nets, st) = nets.decode(&bytes)?;
    }
    let uses_g = o.distance == Distance::WassersteinEntropy;
    if uses_g && st.step == 0 {
        // Start inside the constraint set (many iterations once; one per step afterwards).
        let (gnet, _) = nets.critic.g.spectral_project(&mut st.power, 50);
        nets.critic.g = gnet;
    }
    let gamma = c.gamma;
    while st.step < c.steps {
        if let Some(stop) = ctx.stop_requested() {
            if stop == Stop::Shutdown {
                ctx.save_checkpoint("projection", st.step, nets.encode(&st)?, false)?;
            }
            return Err(TrainError::Stopped(stop));
        }
        let b = draw(p, c.batch_size, &mut st.rng, &dev);
        let costs: Vec<f32> = b.idx.iter().map(|&i| p.c[i]).collect();
        // Critic ascent: the actor's samples enter as constants.
        let (a2, a0) = if state_only {
            (None, None)
        } else {
            let (a2, _) = sample(&nets.actor, b.s2.clone(), b.eps2.clone(), ad);
            let (a0, _) = sample(&nets.actor, b.s0.clone(), b.eps0.clone(), ad);
            (Some(a2.detach()), Some(a0.detach()))
        };
        let du = dual(o, gamma, &nets.critic, &nets.scalars, &b, a2, a0);
        let j_value = f64::from(du.j.clone().into_scalar::<f32>());
        if !j_value.is_finite() {
            return Err(TrainError::Compute(format!(
                "the dual diverged at step {} (J = {j_value}); lower the learning rates",
                st.step
            )));
        }
        let mut grads = du.j.clone().neg().backward();
        let gc = GradientsParams::from_module(&mut grads, &nets.critic);
        let gs = GradientsParams::from_module(&mut grads, &nets.scalars);
        let y = host(du.y.detach());
        let lambda = f64::from(du.lambda.into_scalar::<f32>());
        nets.critic = nets.critic_optim.step(c.lr_critic, nets.critic, gc);
        nets.scalars = nets.scalar_optim.step(c.lr_scalars, nets.scalars, gs);
        let mut sigma_g = 0.0;
        if uses_g {
            let (gnet, s) = nets.critic.g.spectral_project(&mut st.power, c.power_iterations);
            nets.critic.g = gnet;
            sigma_g = s;
        }
        // d*/d^D per sample and the batch's cost under d*.
        let wt: Vec<f32> = y
            .iter()
            .enumerate()
            .map(|(k, v)| density(o, *v, b.w_host.as_ref().map(|w| w[k])) as f32)
            .collect();
        let wsum: f64 = wt.iter().map(|w| f64::from(*w)).sum();
        let cost = wt.iter().zip(&costs).map(|(w, c)| f64::from(w * c)).sum::<f64>() / wsum.max(1e-12);
        let mut actor_loss = f64::NAN;
        if st.step.is_multiple_of(c.actor_every) {
            let n = c.batch_size;
            let w = tensor2(wt.clone(), [n, 1], &dev);
            let mut loss = match c.policy_extraction {
                Extraction::Dual => {
                    let (a2, logp2) = sample(&nets.actor, b.s2.clone(), b.eps2.clone(), ad);
                    let (a0, _) = sample(&nets.actor, b.s0.clone(), b.eps0.clone(), ad);
                    let q2 = nets.critic.q.forward(Tensor::cat(vec![b.s2.clone(), a2], 1));
                    let q0 = nets.critic.q.forward(Tensor::cat(vec![b.s0.clone(), a0], 1));
                    let l = (w * b.mask.clone() * q2).mean().neg() * gamma - q0.mean() * (1.0 - gamma);
                    if c.entropy_bonus > 0.0 {
                        l + logp2.mean() * c.entropy_bonus
                    } else {
                        l
                    }
                }
                Extraction::WeightedBc => (w * fit_loss(c, &nets.actor, b.s.clone(), b.a.clone(), ad)).mean(),
            };
            if c.entropy_bonus > 0.0 && c.policy_extraction == Extraction::WeightedBc {
                let (_, logp) = sample(&nets.actor, b.s.clone(), b.eps2.clone(), ad);
                loss = loss + logp.mean() * c.entropy_bonus;
            }
            actor_loss = f64::from(loss.clone().into_scalar::<f32>());
            let mut grads = loss.backward();
            let ga = GradientsParams::from_module(&mut grads, &nets.actor);
            nets.actor = nets.actor_optim.step(c.lr_actor, nets.actor, ga);
        }
        st.step += 1;
        st.scalars = BTreeMap::from([
            ("dual".to_string(), j_value),
            ("lambda".to_string(), lambda),
            ("cost".to_string(), cost),
            ("mass".to_string(), wsum / wt.len() as f64),
            ("sigma_g".to_string(), f64::from(sigma_g)),
        ]);
        if actor_loss.is_finite() {
            st.scalars.insert("actor_loss".into(), actor_loss);
        }
        cadence(ctx, "projection", st.step, c.steps, &st.scalars, || nets.encode(&st))?;
    }
    ctx.save_checkpoint("projection", st.step, nets.encode(&st)?, true)?;

    // The cost and mass of d* over the whole dataset, on the plain device (fixed noise seed).
    let plain = ctx.device();
    let (actor, critic, scalars) = (nets.actor.valid(), nets.critic.valid(), nets.scalars.valid());
    let mut eg = rng(seed ^ 0xc0_90);
    let (mut wsum, mut wc, mut n) = (0.0f64, 0.0f64, 0usize);
    let (mut ws, mut cs) = (Vec::with_capacity(p.c.len()), Vec::with_capacity(p.c.len()));
    let mut qs = Vec::with_capacity(p.c.len());
    let chunk = 4096;
    let total = p.c.len();
    let mut i = 0;
    while i < total {
        let m = chunk.min(total - i);
        let s = tensor2(p.s[i * od..(i + m) * od].to_vec(), [m, od], &plain);
        let s2 = tensor2(p.s2[i * od..(i + m) * od].to_vec(), [m, od], &plain);
        let j0: Vec<f32> = (0..m)
            .flat_map(|_| {
                let j = p.initial[eg.random_range(0..p.initial.len())];
                p.s[j * od..(j + 1) * od].to_vec()
            })
            .collect();
        let b = Batch {
            s,
            a: tensor2(p.a[i * ad..(i + m) * ad].to_vec(), [m, ad], &plain),
            r: tensor2(p.r[i..i + m].to_vec(), [m, 1], &plain),
            c: tensor2(p.c[i..i + m].to_vec(), [m, 1], &plain),
            w: p.w_r.as_ref().map(|w| tensor2(w[i..i + m].to_vec(), [m, 1], &plain)),
            w_host: None,
            s2: s2.clone(),
            mask: tensor2(p.mask[i..i + m].to_vec(), [m, 1], &plain),
            s0: tensor2(j0, [m, od], &plain),
            eps2: tensor2(normal(m * ad, &mut eg), [m, ad], &plain),
            eps0: tensor2(normal(m * ad, &mut eg), [m, ad], &plain),
            idx: Vec::new(),
        };
        let (a2, a0) = if state_only {
            (None, None)
        } else {
            let (a2, _) = sample(&actor, b.s2.clone(), b.eps2.clone(), ad);
            let (a0, _) = sample(&actor, b.s0.clone(), b.eps0.clone(), ad);
            (Some(a2), Some(a0))
        };
        let du = dual(o, gamma, &critic, &scalars, &b, a2, a0);
        qs.extend(host(du.q_sa).iter().map(|q| f64::from(*q)));
        for (k, (y, c)) in host(du.y).iter().zip(&p.c[i..i + m]).enumerate() {
            let w = density(o, *y, p.w_r.as_ref().map(|w| w[i + k]));
            wsum += w;
            wc += w * f64::from(*c);
            ws.push(w);
            cs.push(f64::from(*c));
        }
        n += m;
        i += m;
    }
    let cost_estimate = wc / wsum.max(1e-12);
    let bound = super::bound::weighted_cost_upper_bound(&ws, &cs, o.confidence);
    let mut result = json!({
            "solver": "neural",
            "budget": o.budget,
            "budget_source": budget_source,
            "distance": o.distance,
            "entropy_base": "data",
            "gamma": gamma,
            "policy_extraction": c.policy_extraction,
            "critic_input": c.critic_input,
            "lambda": st.scalars.get("lambda"),
            "dual": st.scalars.get("dual"),
            "critic_sigma": st.scalars.get("sigma_g"),
            "cost_estimate": cost_estimate,
            "cost_upper_bound": bound.upper,
            "confidence": bound.confidence,
            "mass": wsum / n.max(1) as f64,
            "reward_optimal_data": p.w_r.is_none(),
            "transitions": total,
    });
    deep_merge(&mut result, mass_figures(p, gamma, &ws, cost_estimate, Some(&qs)));
    Ok(Outcome {
        artifact: actor_artifact(actor, c, p, policy_stochastic, cost_estimate)?,
        result,
        cost_estimate,
    })
}

#[cfg(test)]
mod tests {
    use statrs::distribution::{Continuous, ContinuousCDF, Normal};

    use super::*;

    /// A 1-D actor with `k` components fitted to the 4,000 actions `a` at one state (input 1),
    /// 500 per step, Adam at 1e-2; returned on the plain device.
    fn fit_at_one_state(a: &[f32], dist: ActorDistribution, how: ActorFit, k: usize, steps: usize) -> Mlp {
        let dev = Device::flex().autodiff();
        let mut actor = Mlp::new(1, 16, 1, actor_outputs(1, k), Activation::Relu, &mut rng(5), &dev);
        let mut optim: ModuleOptimizer = AdamConfig::new().init();
        for step in 0..steps {
            let batch = a[(step % 8) * 500..(step % 8 + 1) * 500].to_vec();
            let s = tensor2(vec![1.0; 500], [500, 1], &dev);
            let loss = fit_loss_of(dist, how, k, &actor, s, tensor2(batch, [500, 1], &dev), 1).mean();
            let grads = GradientsParams::from_grads(loss.backward(), &actor);
            actor = optim.step(1e-2, actor, grads);
        }
        actor.valid()
    }

    #[test]
    fn the_clipped_likelihood_is_the_density_inside_and_the_censored_mass_on_a_bound() {
        let dev = Device::flex();
        let actor = Mlp::new(3, 8, 1, 4, Activation::Relu, &mut rng(7), &dev);
        // Rows: both inside, upper + inside, lower + upper, inside + lower.
        let s: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
        let a = vec![0.3, -0.7, 1.0, 0.2, -1.0, 1.0, 0.9, -1.0];
        let lp = host(likelihood(
            ActorDistribution::ClippedGaussian,
            &actor,
            tensor2(s.clone(), [4, 3], &dev),
            tensor2(a.clone(), [4, 2], &dev),
            2,
        ));
        let (mu, log_std) = heads(&actor, tensor2(s, [4, 3], &dev), 2);
        let (mu, log_std) = (host(mu), host(log_std));
        for r in 0..4 {
            let mut want = 0.0;
            for k in 0..2 {
                let n = Normal::new(f64::from(mu[r * 2 + k]), f64::from(log_std[r * 2 + k]).exp()).unwrap();
                let x = f64::from(a[r * 2 + k]);
                want += match x {
                    1.0 => n.sf(1.0).ln(),
                    -1.0 => n.cdf(-1.0).ln(),
                    _ => n.ln_pdf(x),
                };
            }
            assert!(
                (f64::from(lp[r]) - want).abs() < 1e-3 * want.abs().max(1.0),
                "row {r}: {} vs {want}",
                lp[r]
            );
        }
        // ln ½erfc beyond the switch at 3 against statrs, to 0.3 %.
        let x = vec![-2.0f32, 0.5, 2.9, 3.1, 6.0, 12.0];
        let got = host(log_half_erfc(tensor2(x.clone(), [1, 6], &dev)));
        let std = Normal::standard();
        for (x, g) in x.iter().zip(&got) {
            let want = std.sf(f64::from(*x) * std::f64::consts::SQRT_2).ln();
            assert!(
                (f64::from(*g) - want).abs() < 3e-3 * want.abs().max(1.0),
                "x {x}: {g} vs {want}"
            );
        }
    }

    #[test]
    fn the_clipped_gaussian_recovers_the_action_before_clipping() {
        // a = clip(0.8 + 0.3·ε): 25 % of the actions sit on the bound 1.
        let mut g = rng(3);
        let a: Vec<f32> = normal(4000, &mut g)
            .iter()
            .map(|e| (0.8 + 0.3 * e).clamp(-1.0, 1.0))
            .collect();
        let fit = |dist: ActorDistribution, how: ActorFit| {
            let actor = fit_at_one_state(&a, dist, how, 1, 600);
            let (mu, log_std) = heads(&actor, tensor2(vec![1.0], [1, 1], &Device::flex()), 1);
            (f64::from(host(mu)[0]), f64::from(host(log_std)[0]).exp())
        };
        let (mu, std) = fit(ActorDistribution::ClippedGaussian, ActorFit::Likelihood);
        assert!(
            (mu - 0.8).abs() < 0.03 && (std - 0.3).abs() < 0.03,
            "clipped: μ {mu}, σ {std}"
        );
        // The tanh-Gaussian reads the bound as atanh(0.999) = 3.8: its mean action tanh(μ)
        // overshoots the data's mean (≈ 0.74) toward the bound.
        let (mu_t, _) = fit(ActorDistribution::TanhGaussian, ActorFit::Likelihood);
        let data_mean = a.iter().map(|x| f64::from(*x)).sum::<f64>() / a.len() as f64;
        assert!(
            mu_t.tanh() > data_mean + 0.05,
            "tanh-Gaussian: tanh(μ) {} vs data mean {data_mean}",
            mu_t.tanh()
        );
        // The squared error puts the served mean action on the data's mean for either
        // distribution, and still fits a spread.
        let (mu_se, std_se) = fit(ActorDistribution::TanhGaussian, ActorFit::SquaredError);
        assert!(
            (mu_se.tanh() - data_mean).abs() < 0.02 && std_se > 0.05,
            "tanh-Gaussian, squared error: tanh(μ) {}, σ {std_se} vs data mean {data_mean}",
            mu_se.tanh()
        );
        let (mu_sc, std_sc) = fit(ActorDistribution::ClippedGaussian, ActorFit::SquaredError);
        assert!(
            (mu_sc - data_mean).abs() < 0.02 && std_sc > 0.2,
            "clipped, squared error: μ {mu_sc}, σ {std_sc} vs data mean {data_mean}"
        );
    }
    #[test]
    fn the_mixture_likelihood_is_the_weighted_sum_of_its_components() {
        use statrs::distribution::Normal;
        let dev = Device::flex();
        let (k, ad) = (3, 2);
        let actor = Mlp::new(3, 8, 1, actor_outputs(ad, k), Activation::Relu, &mut rng(11), &dev);
        let s: Vec<f32> = (0..12).map(|i| (i as f32 * 0.53).cos() * 2.0).collect();
        let a = vec![0.3, -0.7, 1.0, 0.2, -1.0, 1.0, 0.9, -1.0];
        let out = host(actor.forward(tensor2(s.clone(), [4, 3], &dev)));
        let got = host(mixture_log_density(
            ActorDistribution::ClippedGaussian,
            actor.forward(tensor2(s, [4, 3], &dev)),
            tensor2(a.clone(), [4, 2], &dev),
            ad,
            k,
        ));
        let width = actor_outputs(ad, k);
        for r in 0..4 {
            let v: Vec<f64> = out[r * width..(r + 1) * width].iter().map(|x| f64::from(*x)).collect();
            let z: f64 = v[..k].iter().map(|l| l.exp()).sum();
            let mut want = 0.0;
            for j in 0..k {
                let mut density = v[j].exp() / z;
                for d in 0..ad {
                    let mu = v[k + j * ad + d];
                    let log_std = ((v[k + (k + j) * ad + d]).tanh() + 1.0) * 3.5 - 5.0;
                    let n = Normal::new(mu, log_std.exp()).unwrap();
                    let x = f64::from(a[r * ad + d]);
                    density *= match x {
                        1.0 => n.sf(1.0),
                        -1.0 => n.cdf(-1.0),
                        _ => n.pdf(x),
                    };
                }
                want += density;
            }
            let want = want.ln();
            assert!(
                (f64::from(got[r]) - want).abs() < 1e-3 * want.abs().max(1.0),
                "row {r}: {} vs {want}",
                got[r]
            );
        }
    }

    #[test]
    fn a_mixture_actor_keeps_two_opposite_behaviours_apart_where_one_gaussian_averages_them() {
        // 70 % of the actions near +0.6, 30 % near −0.6, at one state.
        let mut g = rng(4);
        let a: Vec<f32> = normal(4000, &mut g)
            .iter()
            .enumerate()
            .map(|(i, e)| if i % 10 < 7 { 0.6 } else { -0.6 } + 0.05 * e)
            .collect();
        let fit = |how: ActorFit, k: usize| {
            let actor = fit_at_one_state(&a, ActorDistribution::ClippedGaussian, how, k, 800);
            host(actor.forward(tensor2(vec![1.0], [1, 1], &Device::flex())))
        };
        let one = fit(ActorFit::SquaredError, 1);
        assert!((one[0] - 0.24).abs() < 0.03, "one Gaussian's mean: {}", one[0]);
        let (k, v) = (3, fit(ActorFit::Likelihood, 3));
        let z: f32 = v[..k].iter().map(|l| l.exp()).sum();
        let weights: Vec<f32> = v[..k].iter().map(|l| l.exp() / z).collect();
        let top = crate::algo::baselines::fqi::argmax(&component_log_densities(&v, 1, k, -5.0, 2.0));
        // The mass near each mode, however the components split it.
        let near = |m: f32| {
            (0..k)
                .filter(|j| (v[k + j] - m).abs() < 0.1)
                .map(|j| weights[j])
                .sum::<f32>()
        };
        assert!(
            (v[k + top] - 0.6).abs() < 0.05,
            "densest component at {} ({weights:?}, {v:?})",
            v[k + top]
        );
        assert!(
            (near(0.6) - 0.7).abs() < 0.05 && (near(-0.6) - 0.3).abs() < 0.05,
            "{weights:?}, {v:?}"
        );
    }
}
