//! The learning code: pure compute on burn tensors, no HTTP, SQL or files. A trainer gets the
//! in-memory `Dataset`, its typed config and a small [`TrainContext`] (report progress, save /
//! restore a checkpoint, check for cancellation), so the same trainer runs in a job worker and
//! from `warden train` on the command line.

pub mod artifact;
pub mod backend;
pub mod baselines;
pub mod calibration;
pub mod checkpoint;
pub mod config;
pub mod copo;
pub mod episode_bc;
pub mod fisor;
pub mod iql;
pub mod memory;
pub mod nn;
pub mod registry;
pub mod sdqc;
pub mod stats;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub use backend::ComputeBackend;

/// Why a trainer stopped early.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stop {
    /// The user cancelled the job.
    Cancelled,
    /// The worker is shutting down; the job continues elsewhere from its checkpoint.
    Shutdown,
    /// The worker lost its lease (another worker owns the job now).
    LeaseLost,
}

// Serde: a trainer process sends its error to the worker.
#[derive(Debug, Clone, thiserror::Error, Serialize, Deserialize)]
pub enum TrainError {
    #[error("config: {0}")]
    Config(String),
    #[error("dataset: {0}")]
    Data(String),
    #[error("stopped: {0:?}")]
    Stopped(Stop),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("compute: {0}")]
    Compute(String),
    /// A failure injected through the config (`fail_at_step`), for testing retries.
    #[error("injected failure at step {0}")]
    Injected(u64),
    /// The trainer process died (signal, abort, non-zero exit) without an answer.
    #[error("trainer process died: {0}")]
    Crashed(String),
}

/// One progress report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub phase: String,
    pub step: u64,
    pub total: u64,
    /// Losses and other scalars at this step.
    pub scalars: BTreeMap<String, f64>,
}

/// What a trainer may ask of whoever runs it.
pub trait TrainContext {
    /// The plain compute device (trainers add `.autodiff()` for training).
    fn device(&self) -> burn::tensor::Device;
    /// 1 for the first attempt; retries and resumes count up.
    fn attempt(&self) -> u32;
    fn report(&mut self, progress: &Progress);
    /// Whether to stop now (checked at least once per training step).
    fn stop_requested(&self) -> Option<Stop>;
    /// Stores a checkpoint (atomically, checksummed). `is_final` marks the last one.
    fn save_checkpoint(&mut self, phase: &str, step: u64, data: Vec<u8>, is_final: bool) -> Result<(), TrainError>;
    /// The newest intact checkpoint, if any (corrupt ones are reported and skipped).
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError>;
}

/// A context that reports nothing, never stops, discards checkpoints and offers at most one to
/// resume from (reports that print their own progress; checkpoint replay).
pub struct Silent {
    pub device: burn::tensor::Device,
    pub checkpoint: Option<Vec<u8>>,
}

impl TrainContext for Silent {
    fn device(&self) -> burn::tensor::Device {
        self.device.clone()
    }
    fn attempt(&self) -> u32 {
        1
    }
    fn report(&mut self, _: &Progress) {}
    fn stop_requested(&self) -> Option<Stop> {
        None
    }
    fn save_checkpoint(&mut self, _: &str, _: u64, _: Vec<u8>, _: bool) -> Result<(), TrainError> {
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        Ok(self.checkpoint.take())
    }
}

/// Named byte blobs: (file or blob name, bytes).
pub type NamedBlobs = Vec<(String, Vec<u8>)>;

/// A trained policy as files plus what its manifest should say.
#[derive(Debug, Clone)]
pub struct Artifact {
    /// (file name, bytes) of every weight file.
    pub files: NamedBlobs,
    /// Observation normalization and any algorithm-specific serving parameters.
    pub serving: serde_json::Value,
}

#[derive(Debug, Clone)]
pub struct TrainOutcome {
    pub artifact: Artifact,
    /// The job's `result`: an algorithm-specific JSON object.
    pub result: serde_json::Value,
}

/// A runnable training algorithm.
pub trait Trainer: Send {
    fn run(&self, data: &crate::dataset::Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError>;
}
