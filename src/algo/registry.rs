//! Algorithm names → typed configs and trainers. Job submission validates through here, so a
//! bad config is refused before it is queued.

use serde_json::Value;

use super::Trainer;
use super::baselines::bc::{Bc, BcConfig};
use super::baselines::bplc::{Bplc, BplcConfig};
use super::copo::{Copo, CopoConfig};
use super::fisor::{Fisor, FisorConfig};
use super::sdqc::{Sdqc, SdqcConfig};

/// Job algorithms that train on a dataset.
pub const TRAINING: [&str; 6] = ["bc-all", "bc-safe", "bplc", "copo", "fisor", "sdqc"];

/// Validates `config` for `algorithm` and returns it with every default filled in.
pub fn validate(algorithm: &str, config: &Value) -> Result<Value, String> {
    match algorithm {
        "bc-all" | "bc-safe" => BcConfig::parse(config).map(|(_, echo)| echo),
        "bplc" => BplcConfig::parse(config).map(|(_, echo)| echo),
        "copo" => CopoConfig::parse(config).map(|(_, echo)| echo),
        "fisor" => FisorConfig::parse(config).map(|(_, echo)| echo),
        "sdqc" => SdqcConfig::parse(config).map(|(_, echo)| echo),
        "eval" => crate::env::eval::EvalSpec::parse(config).map(|(_, echo)| echo),
        other => Err(format!(
            "unknown algorithm `{other}`; available: {}, eval",
            TRAINING.join(", ")
        )),
    }
}

/// The evaluation job (no dataset; rolls a served policy out on a built-in environment).
pub const EVAL: &str = "eval";

/// Whether the algorithm needs a `dataset`.
pub fn needs_dataset(algorithm: &str) -> bool {
    TRAINING.contains(&algorithm)
}

/// Builds the trainer for a validated config.
pub fn trainer(algorithm: &str, config: &Value, seed: u64) -> Result<Box<dyn Trainer>, String> {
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
            Ok(Box::new(Bplc { config }))
        }
        "copo" => {
            let (config, _) = CopoConfig::parse(config)?;
            Ok(Box::new(Copo { config, seed }))
        }
        "fisor" => {
            let (config, _) = FisorConfig::parse(config)?;
            Ok(Box::new(Fisor { config, seed }))
        }
        "sdqc" => {
            let (config, _) = SdqcConfig::parse(config)?;
            Ok(Box::new(Sdqc { config, seed }))
        }
        other => Err(format!("unknown algorithm `{other}`")),
    }
}
