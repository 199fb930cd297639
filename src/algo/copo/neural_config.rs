//! The continuous (neural) solver's configuration, `config.neural` of a `copo` job, and the
//! episode projection's keys that belong to `episode-bc`.

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::algo::baselines::mlp_serving::Squash;
use crate::algo::config::{Preset, check_range};
use crate::algo::nn::gaussian_actor::MAX_COMPONENTS;
pub use crate::algo::nn::gaussian_actor::{ActorDistribution, ActorFit};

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
