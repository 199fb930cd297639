//! Running jobs: worker tasks that claim jobs from the database queue with a lease, run the
//! trainer in a child process (or on a blocking thread), heartbeat, checkpoint, retry and register the policy; and the
//! same trainers run locally by `warden train`.

pub mod child;
pub mod context;
pub mod eval;
pub mod isolated;
pub mod local;
pub mod pipe;
pub mod replay;
pub mod worker;

pub use worker::spawn_workers;

use crate::algo::{ComputeBackend, TrainOutcome};
use crate::dataset::Space;
use crate::policy::artifact::{FORMAT, Manifest};
use crate::store::now_rfc3339;

/// The manifest of a freshly trained policy (files are filled in when written).
#[allow(clippy::too_many_arguments)]
pub fn manifest_for(
    policy_id: &str,
    algorithm: &str,
    config: serde_json::Value,
    seed: u64,
    job_id: Option<String>,
    dataset_id: Option<String>,
    dataset_content_hash: String,
    spaces: (Space, Space),
    outcome: &TrainOutcome,
    backend: ComputeBackend,
) -> Manifest {
    let serving = outcome.artifact.serving.clone();
    let normalization = serving.pointer("/encoding").map_or(
        serde_json::Value::Null,
        |e| serde_json::json!({"obs_mean": e.get("obs_mean"), "obs_std": e.get("obs_std")}),
    );
    Manifest {
        format: FORMAT.into(),
        id: policy_id.to_string(),
        algorithm: algorithm.to_string(),
        config,
        seed,
        job_id,
        dataset_id,
        dataset_content_hash,
        observation_space: spaces.0,
        action_space: spaces.1,
        normalization,
        serving,
        result: outcome.result.clone(),
        compute_backend: backend.as_str().into(),
        warden_version: env!("CARGO_PKG_VERSION").into(),
        created_at: now_rfc3339(),
        files: Vec::new(),
    }
}
