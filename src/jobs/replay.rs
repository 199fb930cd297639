//! A policy artifact from a training checkpoint (an `eval` job may target a checkpoint id): the
//! trainer is resumed from the checkpoint with its step budget cut there
//! (`registry::truncate_at_checkpoint`), so the artifact comes from exactly the code that ends
//! a job, and nothing trains further.

use crate::algo::{Silent, TrainError, TrainOutcome, registry};
use crate::dataset::Dataset;

/// What the job would have returned had it ended at this checkpoint.
pub fn outcome_at_checkpoint(
    algorithm: &str,
    truncated_config: &serde_json::Value,
    seed: u64,
    dataset: &Dataset,
    checkpoint: Vec<u8>,
    device: burn::tensor::Device,
) -> Result<TrainOutcome, TrainError> {
    let trainer = registry::trainer(algorithm, truncated_config, seed).map_err(TrainError::from)?;
    let mut ctx = Silent {
        device,
        checkpoint: Some(checkpoint),
    };
    trainer.run(dataset, &mut ctx)
}
