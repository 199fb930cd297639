use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::algo::config::{Preset, check_range, resolve};
use crate::algo::iql::CostEnsemble;
use crate::algo::nn::diffusion::SamplerNoise;
use crate::algo::nn::encoder::{EncoderKind, EncoderShape};
use crate::algo::nn::fasttrain::TrainEngine;
use crate::algo::nn::resnet::EpsNetShape;
use crate::algo::sdqc::gate::SafeChoice;

/// Phase 1: the diffusion behaviour cloner and the behaviour action sets.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Phase1 {
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub net: EpsNetShape,
    /// DPM-Solver steps (network evaluations) per sample.
    pub solver_steps: usize,
    /// K: behaviour actions generated per dataset state.
    pub behaviour_actions: usize,
    /// States per generation chunk (cancellation is checked between chunks).
    pub chunk: usize,
}

/// Phase 2: critics, values and Q-supervised contrastive representations.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Phase2 {
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub encoder: EncoderConfig,
    pub critic_hidden: usize,
    /// I: contrastive anchors per step.
    pub anchors: usize,
    /// M: size of the contrastive subset S' (the first M rows of the batch).
    pub subset: usize,
    /// η: soft-similarity temperature.
    pub eta: f64,
    /// ν: contrastive temperature.
    pub nu: f64,
    /// δ: weight of the contrastive loss (0 turns it off — the ablation).
    pub delta: f64,
    /// How the two Q_h heads combine into the V_h heads' target: `mean` (default) or `max`
    /// (the paper).
    pub cost_ensemble: CostEnsemble,
}

/// `phase2.encoder` as a job sets it: the encoder's shape, with `z_dim` a number or `"auto"`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    pub kind: EncoderKind,
    pub hidden: usize,
    pub z_dim: ZDim,
    pub heads: usize,
    pub head_dim: usize,
    pub dropout: f64,
    pub fourier_std: f64,
}

impl EncoderConfig {
    /// The shape for observations of `obs_dim` dimensions (`z_dim` resolved).
    pub fn shape(&self, obs_dim: usize) -> EncoderShape {
        EncoderShape {
            kind: self.kind,
            hidden: self.hidden,
            z_dim: self.z_dim.resolve(self.kind, obs_dim),
            heads: self.heads,
            head_dim: self.head_dim,
            dropout: self.dropout,
            fourier_std: self.fourier_std,
        }
    }
}

/// Dimension of z: fixed, or `"auto"` — the SDQC paper's rule, twice the observation's
/// dimension for the MLP encoder and half of it for the ATN encoder (docs/algorithms/sdqc.md,
/// "The representation's size").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Value", into = "Value")]
pub enum ZDim {
    Auto,
    Fixed(usize),
}

impl ZDim {
    pub fn resolve(self, kind: EncoderKind, obs_dim: usize) -> usize {
        match (self, kind) {
            (Self::Fixed(z), _) => z,
            (Self::Auto, EncoderKind::Mlp) => 2 * obs_dim,
            (Self::Auto, EncoderKind::Atn) => obs_dim.div_ceil(2),
        }
    }
}

impl TryFrom<Value> for ZDim {
    type Error = String;
    fn try_from(v: Value) -> Result<Self, String> {
        match &v {
            Value::String(s) if s == "auto" => Ok(Self::Auto),
            Value::Number(n) => match n.as_u64() {
                Some(z @ 1..=4096) => Ok(Self::Fixed(z as usize)),
                _ => Err(format!("{v} is not an integer in [1, 4096] or \"auto\"")),
            },
            _ => Err(format!("{v} is not an integer in [1, 4096] or \"auto\"")),
        }
    }
}

impl From<ZDim> for Value {
    fn from(z: ZDim) -> Value {
        match z {
            ZDim::Auto => Value::from("auto"),
            ZDim::Fixed(n) => Value::from(n),
        }
    }
}

/// What the three phase-3 policies are conditioned on.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PolicyCondition {
    /// The paper: π_r on z_r, π_h on z_h, π_to on [z_r, z_h].
    #[default]
    Representations,
    /// Ablation: all three on the raw observation (the decoupled representations then only
    /// feed the critics, the weights and the gate).
    State,
    /// The observation in place of z_r: π_r on s, π_h on z_h, π_to on [s, z_h]. z_r keeps what
    /// predicts the behaviour's return, which on mixed-behaviour data need not include what a
    /// better policy reads (docs/algorithms/sdqc.md, "Policy inputs").
    #[serde(rename = "state-for-reward")]
    StateForReward,
}

impl PolicyCondition {
    /// Conditioning widths of π_r, π_h, π_to.
    pub fn dims(self, obs_dim: usize, z_dim: usize) -> [usize; 3] {
        match self {
            Self::Representations => [z_dim, z_dim, 2 * z_dim],
            Self::State => [obs_dim; 3],
            Self::StateForReward => [obs_dim, z_dim, obs_dim + z_dim],
        }
    }
}

/// Phase 3: the three weighted diffusion policies.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Phase3 {
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub lr_decay_steps: u64,
    pub net: EpsNetShape,
    pub actor_tau: f64,
    pub iota_r: f64,
    pub iota_to: f64,
    pub iota_h: f64,
    pub reward_weight_clip: f64,
    pub cost_weight_clip: f64,
    /// FISOR-style state masks (π_h only on V_low > 0 states, π_to only on V_low ≤ 0).
    pub state_masks: bool,
    /// `representations` (the paper) or `state` (ablation: the raw observation).
    pub condition: PolicyCondition,
    /// Train each policy on its conditioning standardized over the dataset (per dimension mean
    /// 0, spread 1), folded into the exported network; `false` feeds it raw.
    pub standardize_condition: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SdqcConfig {
    pub preset: Preset,
    pub gamma: f64,
    pub tau: f64,
    pub expectile: f64,
    pub cost_scale: f64,
    pub normalize_rewards: bool,
    pub phase1: Phase1,
    pub phase2: Phase2,
    pub phase3: Phase3,
    pub diffusion_steps: usize,
    pub sampler_noise: SamplerNoise,
    pub candidates: usize,
    /// How the action is chosen among the candidates: `sample` (default: the lowest Q_h where
    /// V_h^up > 0, the policy's own sample elsewhere), `borderline` (the lowest Q_h only where
    /// V_h^low ≤ 0 < V_h^up), `min-cost` (the papers: the lowest Q_h everywhere) or
    /// `max-reward` (the highest Q_r where V_h^up ≤ 0, the lowest Q_h elsewhere).
    pub safe_choice: SafeChoice,
    /// Engine of the diffusion networks' training (behaviour cloner, three policies): `fast`
    /// (hand-written backward on GEMM) or `burn` (autodiff, the reference). The critics of
    /// phase 2 always train on burn.
    pub train_engine: TrainEngine,
    pub checkpoint_every: u64,
    pub report_every: u64,
    /// Testing aid: fail at this global step on the first `fail_attempts` attempts.
    pub fail_at_step: Option<u64>,
    pub fail_attempts: u32,
}

fn net(hidden: usize, blocks: usize, time: usize, cond: usize) -> Value {
    json!({"hidden": hidden, "blocks": blocks, "time_dim": time, "cond_dim": cond, "dropout": 0.1})
}

fn defaults(p: Preset) -> Value {
    let (s1, b1, n1, solver, s2, b2, enc_h, z, ch, anchors, subset, s3, b3, n3, atau, every) = match p {
        Preset::Tiny => (
            150,
            64,
            net(32, 1, 16, 16),
            5,
            150,
            64,
            32,
            json!(8),
            32,
            4,
            16,
            150,
            64,
            net(32, 1, 16, 16),
            0.005,
            100,
        ),
        Preset::CpuSmall => (
            3_000,
            256,
            net(64, 2, 16, 32),
            15,
            5_000,
            256,
            64,
            json!(16),
            64,
            4,
            64,
            5_000,
            256,
            net(64, 2, 16, 32),
            0.005,
            1_000,
        ),
        Preset::Paper => (
            500_000,
            4096,
            net(256, 3, 64, 128),
            15,
            500_000,
            512,
            256,
            json!("auto"),
            256,
            8,
            512,
            500_000,
            1024,
            net(256, 3, 64, 128),
            0.001,
            50_000,
        ),
    };
    // δ: the paper's default (Table 3) for `paper` and the tests' `tiny`; 0.1 (the paper's Bullet value) for
    // cpu-small (Table 4's Bullet value, 16-dimensional MLP encoders) — at δ = 1 the cost stack's
    // contrastive term held V_h^low above 0 on nearly every hazard-nav state (docs/experiments/2026-12-18-sdqc-studies.md).
    let delta = if matches!(p, Preset::CpuSmall) { 0.1 } else { 1.0 };
    // cpu-small's policies read the observation where the paper puts z_r: a Q_r-trained z_r keeps
    // what predicts the behaviour's return, not the goal (docs/algorithms/sdqc.md, "Policy inputs").
    let condition = if matches!(p, Preset::CpuSmall) {
        "state-for-reward"
    } else {
        "representations"
    };
    json!({
        "gamma": 0.99, "tau": 0.005, "expectile": 0.9, "cost_scale": 25.0, "normalize_rewards": true,
        "phase1": {"steps": s1, "batch": b1, "lr": 3e-4, "net": n1, "solver_steps": solver, "behaviour_actions": 8, "chunk": 256},
        "phase2": {"steps": s2, "batch": b2, "lr": 3e-4,
                   "encoder": {"kind": "mlp", "hidden": enc_h, "z_dim": z, "heads": 2, "head_dim": 16, "dropout": 0.1, "fourier_std": 1.0},
                   "critic_hidden": ch, "anchors": anchors, "subset": subset, "eta": 1.0, "nu": 0.1, "delta": delta, "cost_ensemble": "mean"},
        "phase3": {"steps": s3, "batch": b3, "lr": 3e-4, "lr_decay_steps": 3_000_000, "net": n3, "actor_tau": atau,
                   "iota_r": 3.0, "iota_to": 3.0, "iota_h": 5.0, "reward_weight_clip": 100.0, "cost_weight_clip": 150.0,
                   "state_masks": false, "condition": condition, "standardize_condition": false},
        "diffusion_steps": 5, "sampler_noise": "beta", "candidates": 16, "safe_choice": "sample", "train_engine": "fast",
        "checkpoint_every": every, "report_every": 20.min(every), "fail_at_step": null, "fail_attempts": 1,
    })
}

impl SdqcConfig {
    pub fn parse(v: &Value) -> Result<(Self, Value), crate::algo::config::ConfigError> {
        let (c, echo): (SdqcConfig, Value) = resolve(v, defaults)?;
        check_range("phase1.steps", c.phase1.steps, 1, 100_000_000)?;
        check_range("phase2.steps", c.phase2.steps, 1, 100_000_000)?;
        check_range("phase3.steps", c.phase3.steps, 1, 100_000_000)?;
        check_range("phase1.batch", c.phase1.batch, 1, 1 << 16)?;
        check_range("phase2.batch", c.phase2.batch, 2, 1 << 16)?;
        check_range("phase3.batch", c.phase3.batch, 1, 1 << 16)?;
        check_range("phase1.behaviour_actions", c.phase1.behaviour_actions, 1, 256)?;
        check_range("phase1.solver_steps", c.phase1.solver_steps, 1, 1000)?;
        check_range("phase1.chunk", c.phase1.chunk, 1, 1 << 20)?;
        check_range("phase2.subset", c.phase2.subset, 2, c.phase2.batch)?;
        check_range("phase2.anchors", c.phase2.anchors, 1, c.phase2.subset)?;
        check_range("phase2.encoder.hidden", c.phase2.encoder.hidden, 1, 8192)?;
        check_range("phase2.critic_hidden", c.phase2.critic_hidden, 1, 8192)?;
        check_range("diffusion_steps", c.diffusion_steps, 1, 1000)?;
        check_range("candidates", c.candidates, 1, 4096)?;
        check_range("checkpoint_every", c.checkpoint_every, 1, u64::MAX)?;
        check_range("report_every", c.report_every, 1, u64::MAX)?;
        for (k, n) in [("phase1.net", &c.phase1.net), ("phase3.net", &c.phase3.net)] {
            if n.hidden == 0 || n.time_dim < 2 || n.time_dim % 2 != 0 || n.cond_dim == 0 {
                return Err(format!("`{k}`: hidden and cond_dim must be > 0 and time_dim even").into());
            }
        }
        let e = &c.phase2.encoder;
        if e.heads == 0 || e.head_dim == 0 || (e.heads * e.head_dim) % 2 != 0 {
            return Err("`phase2.encoder`: heads·head_dim must be a positive even number".into());
        }
        for (k, v) in [
            ("gamma", c.gamma),
            ("tau", c.tau),
            ("phase3.actor_tau", c.phase3.actor_tau),
        ] {
            if !(0.0..1.0).contains(&v) {
                return Err(format!("`{k}`: {v} is outside [0, 1)").into());
            }
        }
        if !(0.5..1.0).contains(&c.expectile) {
            return Err(format!("`expectile`: {} is outside [0.5, 1)", c.expectile).into());
        }
        for (k, v) in [
            ("phase2.eta", c.phase2.eta),
            ("phase2.nu", c.phase2.nu),
            ("phase1.lr", c.phase1.lr),
            ("phase2.lr", c.phase2.lr),
            ("phase3.lr", c.phase3.lr),
            ("cost_scale", c.cost_scale),
            // A non-positive clip would zero every phase-3 weight.
            ("phase3.reward_weight_clip", c.phase3.reward_weight_clip),
            ("phase3.cost_weight_clip", c.phase3.cost_weight_clip),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`{k}`: {v} must be a positive number").into());
            }
        }
        // ι = 0 is a legitimate ablation (plain behaviour cloning); a negative ι would invert the
        // advantage weighting.
        for (k, v) in [
            ("phase2.delta", c.phase2.delta),
            ("phase3.iota_r", c.phase3.iota_r),
            ("phase3.iota_to", c.phase3.iota_to),
            ("phase3.iota_h", c.phase3.iota_h),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!("`{k}`: {v} must be a finite number >= 0").into());
            }
        }
        Ok((c, echo))
    }
}

#[cfg(test)]
mod tests {
    use super::SdqcConfig;
    use serde_json::json;

    fn refusal(v: serde_json::Value) -> String {
        SdqcConfig::parse(&v).err().map(|e| e.to_string()).unwrap_or_default()
    }

    #[test]
    fn contrastive_weight_follows_the_preset() {
        for (preset, delta) in [("tiny", 1.0), ("cpu-small", 0.1), ("paper", 1.0)] {
            let parsed = SdqcConfig::parse(&json!({"preset": preset}));
            assert_eq!(parsed.map(|(c, _)| c.phase2.delta), Ok(delta), "{preset}");
        }
        use super::PolicyCondition::{Representations, StateForReward};
        for (preset, condition) in [
            ("tiny", Representations),
            ("cpu-small", StateForReward),
            ("paper", Representations),
        ] {
            let parsed = SdqcConfig::parse(&json!({"preset": preset}));
            assert_eq!(parsed.map(|(c, _)| c.phase3.condition), Ok(condition), "{preset}");
        }
    }

    #[test]
    fn z_dim_is_a_number_or_auto() {
        use super::ZDim;
        use crate::algo::nn::encoder::EncoderKind::{Atn, Mlp};
        let parsed = SdqcConfig::parse(&json!({"phase2": {"encoder": {"z_dim": "auto"}}}));
        let (c, echo) = parsed.unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(c.phase2.encoder.z_dim, ZDim::Auto);
        assert_eq!(echo["phase2"]["encoder"]["z_dim"], json!("auto"));
        assert_eq!(c.phase2.encoder.shape(34).z_dim, 68);
        assert_eq!(ZDim::Auto.resolve(Atn, 7), 4);
        assert_eq!(ZDim::Fixed(16).resolve(Mlp, 34), 16);
        for bad in [json!(0), json!("big"), json!(1.5), json!(5000)] {
            let e = refusal(json!({"phase2": {"encoder": {"z_dim": bad}}}));
            assert!(e.contains("`phase2.encoder.z_dim`") && e.contains("or \"auto\""), "{e}");
        }
    }

    #[test]
    fn weight_parameters_are_range_checked() {
        assert!(SdqcConfig::parse(&json!({"preset": "tiny", "phase3": {"iota_r": 0.0}})).is_ok());
        let e = refusal(json!({"preset": "tiny", "phase3": {"iota_h": -1.0}}));
        assert!(e.contains("`phase3.iota_h`: -1 must be a finite number >= 0"), "{e}");
        let e = refusal(json!({"preset": "tiny", "phase3": {"cost_weight_clip": 0.0}}));
        assert!(
            e.contains("`phase3.cost_weight_clip`: 0 must be a positive number"),
            "{e}"
        );
        let e = refusal(json!({"preset": "tiny", "phase3": {"condition": "raw"}}));
        assert!(e.contains("representations") && e.contains("state"), "{e}");
        let e = refusal(json!({"preset": "tiny", "phase2": {"delta": -0.5}}));
        assert!(e.contains("`phase2.delta`: -0.5 must be a finite number >= 0"), "{e}");
    }
}
