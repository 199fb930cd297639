//! Algorithm names → typed configs and trainers. Job submission validates through here, so a
//! bad config is refused before it is queued.

use serde_json::Value;

use super::Trainer;
use super::baselines::bc::{Bc, BcConfig};
use super::baselines::bplc::{Bplc, BplcConfig};
use super::config::ConfigError;
use super::copo::{Copo, CopoConfig};
use super::fisor::{Fisor, FisorConfig};
use super::sdqc::{Sdqc, SdqcConfig};

/// Job algorithms that train on a dataset.
pub const TRAINING: [&str; 7] = ["bc-all", "bc-safe", "bplc", "copo", "episode-bc", "fisor", "sdqc"];

/// Validates `config` for `algorithm` and returns it with every default filled in.
pub fn validate(algorithm: &str, config: &Value) -> Result<Value, ConfigError> {
    match algorithm {
        "bc-all" | "bc-safe" => BcConfig::parse(config).map(|(_, echo)| echo),
        "bplc" => BplcConfig::parse(config).map(|(_, echo)| echo),
        "copo" => CopoConfig::parse(config).map(|(_, echo)| echo),
        "episode-bc" => super::episode_bc::parse(config).map(|(_, echo)| echo),
        "fisor" => FisorConfig::parse(config).map(|(_, echo)| echo),
        "sdqc" => SdqcConfig::parse(config).map(|(_, echo)| echo),
        "eval" => crate::env::eval::EvalSpec::parse(config)
            .map(|(_, echo)| echo)
            .map_err(ConfigError::Invalid),
        other => Err(ConfigError::UnknownAlgorithm {
            name: other.to_string(),
            available: format!("{}, eval", TRAINING.join(", ")),
        }),
    }
}

/// Why a checkpoint cannot be served as a policy.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CutError {
    #[error("a checkpoint at step 0 holds an untrained policy")]
    Untrained,
    #[error(
        "this checkpoint is from a margin re-solve (the projection at a tightened budget, mid-solve); only the first solve's `projection` checkpoints, or the job's policy, can be evaluated"
    )]
    MarginResolve,
    /// A phase whose checkpoints hold no complete policy.
    #[error("this checkpoint is from {what} `{phase}` {kind}{holds}")]
    NoPolicy {
        phase: String,
        what: &'static str,
        kind: &'static str,
        holds: String,
    },
    #[error("checkpoint step {step} is not inside {phase} ({before} take {steps} steps)")]
    OutsidePhase {
        step: u64,
        phase: &'static str,
        before: &'static str,
        steps: u64,
    },
    #[error("`{0}` is not a COPO checkpoint phase")]
    UnknownPhase(String),
    #[error("`{0}` checkpoints cannot be evaluated")]
    NotEvaluable(String),
}

impl CutError {
    /// The checkpoint's step counted from the start of `phase`, which the `earlier` phases'
    /// `before` steps precede; a step not inside it is refused.
    pub fn step_within(step: u64, before: u64, phase: &'static str, earlier: &'static str) -> Result<u64, Self> {
        step.checked_sub(before).filter(|s| *s > 0).ok_or(Self::OutsidePhase {
            step,
            phase,
            before: earlier,
            steps: before,
        })
    }
}

/// The evaluation job (no dataset; rolls a served policy out on a built-in environment).
pub const EVAL: &str = "eval";

/// Prefix of checkpoint ids (an `eval` job's `target_policy` may name one).
pub const CHECKPOINT_PREFIX: &str = "ckpt_";

/// The job's (resolved) config with its training budget cut at a checkpoint, so that `run`
/// resumed from that checkpoint builds the artifact the job would have produced had it ended
/// there — through the same code as a finished job, without training further. Refused where a
/// checkpoint holds no complete policy.
pub fn truncate_at_checkpoint(algorithm: &str, config: &Value, phase: &str, step: u64) -> Result<Value, CutError> {
    let mut c = config.clone();
    let set = |c: &mut Value, path: &[&str], v: u64| {
        let mut node = c;
        for k in &path[..path.len() - 1] {
            node = &mut node[*k];
        }
        node[path[path.len() - 1]] = Value::from(v);
    };
    if step == 0 {
        return Err(CutError::Untrained);
    }
    match algorithm {
        "bc-all" | "bc-safe" | "fisor" => set(&mut c, &["steps"], step),
        // Both BPLC versions checkpoint once per round of the game.
        "bplc" => set(&mut c, &["iterations"], step),
        "copo" | "episode-bc" => {
            // Tabular and neural COPO count their own steps; only one of them runs. The staged
            // continuous run (Algorithm 1 stages A–C) numbers its checkpoints job-wide.
            if phase == super::copo::train::PHASE_MARGIN {
                return Err(CutError::MarginResolve);
            }
            let own = if phase == "projection" {
                step
            } else {
                super::copo::staged::projection_step(config, phase, step)?
            };
            set(&mut c, &["steps"], own);
            set(&mut c, &["neural", "steps"], own);
        }
        "sdqc" => {
            if phase != "policies" {
                return Err(CutError::NoPolicy {
                    phase: phase.to_string(),
                    what: "SDQC's",
                    kind: "phase",
                    holds: "; only `policies` (phase 3) checkpoints hold the three policies".into(),
                });
            }
            let n = |k: &str| config.pointer(k).and_then(Value::as_u64).unwrap_or(0);
            let before = n("/phase1/steps") + n("/phase2/steps");
            let in_phase = CutError::step_within(step, before, "phase 3", "phases 1–2")?;
            set(&mut c, &["phase3", "steps"], in_phase);
        }
        other => return Err(CutError::NotEvaluable(other.to_string())),
    }
    Ok(c)
}

/// Whether the algorithm needs a `dataset`.
pub fn needs_dataset(algorithm: &str) -> bool {
    TRAINING.contains(&algorithm)
}

/// Builds the trainer for a validated config.
pub fn trainer(algorithm: &str, config: &Value, seed: u64) -> Result<Box<dyn Trainer>, ConfigError> {
    match algorithm {
        "bc-all" | "bc-safe" => {
            let (config, _) = BcConfig::parse(config)?;
            Ok(Box::new(Bc {
                config,
                safe_only: algorithm == "bc-safe",
                seed,
            }))
        }
        "bplc" => {
            let (config, _) = BplcConfig::parse(config)?;
            Ok(Box::new(Bplc { config, seed }))
        }
        "copo" => {
            let (config, _) = CopoConfig::parse(config)?;
            Ok(Box::new(Copo { config, seed }))
        }
        "episode-bc" => {
            let (config, _) = super::episode_bc::parse(config)?;
            Ok(Box::new(super::episode_bc::EpisodeBc {
                inner: Copo { config, seed },
            }))
        }
        "fisor" => {
            let (config, _) = FisorConfig::parse(config)?;
            Ok(Box::new(Fisor { config, seed }))
        }
        "sdqc" => {
            let (config, _) = SdqcConfig::parse(config)?;
            Ok(Box::new(Sdqc { config, seed }))
        }
        other => Err(ConfigError::UnknownAlgorithm {
            name: other.to_string(),
            available: TRAINING.join(", "),
        }),
    }
}
