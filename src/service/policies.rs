//! Serving policies: load (and cache) artifacts, validate observations, compute actions off the
//! async runtime, shed load beyond `inference.max_concurrent`.

use std::sync::Arc;
use std::time::Instant;

use rand::RngExt;

use super::Warden;
use crate::algo::sdqc::gate::Gate;
use crate::error::{ApiError, Code};
use crate::policy::runtime::{ActOptions, ActOutput, LoadedPolicy, PolicyError};

/// Options as callers send them.
#[derive(Debug, Clone, Default)]
pub struct ActRequestOptions {
    pub seed: Option<u64>,
    pub candidates: Option<u32>,
    pub gate: Option<String>,
    pub return_candidates: bool,
}

/// A computed action with its policy and server-side compute time.
#[derive(Debug, Clone)]
pub struct Served {
    pub policy: String,
    pub output: ActOutput,
    pub latency_us: u64,
}

impl From<PolicyError> for ApiError {
    fn from(e: PolicyError) -> Self {
        match e {
            PolicyError::Observation(m) => ApiError::invalid(format!("observation: {m}")),
            other => ApiError::internal(other.to_string()),
        }
    }
}

impl ActRequestOptions {
    fn resolve(&self) -> Result<ActOptions, ApiError> {
        let gate = match &self.gate {
            None => Gate::All,
            Some(g) if g.is_empty() => Gate::All,
            Some(g) => g.parse::<Gate>().map_err(ApiError::invalid)?,
        };
        if let Some(c) = self.candidates
            && !(1..=4096).contains(&c)
        {
            return Err(ApiError::invalid(format!("`candidates`: {c} is outside [1, 4096]")));
        }
        Ok(ActOptions {
            seed: self.seed.unwrap_or_else(|| rand::rng().random()),
            candidates: self.candidates.map(|c| c as usize),
            gate,
            return_candidates: self.return_candidates,
        })
    }
}

impl Warden {
    /// The loaded policy with this id (loaded once, then cached).
    pub async fn policy_runtime(&self, id: &str) -> Result<Arc<LoadedPolicy>, ApiError> {
        if let Some(p) = self.policy_cache.lock().ok().and_then(|c| c.get(id).cloned()) {
            return Ok(p);
        }
        self.db
            .policy(id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no policy with id `{id}`")))?;
        let dir = self.blobs.policy_dir(id);
        let device = self.config.compute.backend.device();
        let loaded = tokio::task::spawn_blocking(move || LoadedPolicy::load_dir(&dir, &device))
            .await
            .map_err(|e| ApiError::internal(e.to_string()))??;
        let loaded = Arc::new(loaded);
        if let Ok(mut c) = self.policy_cache.lock() {
            c.insert(id.to_string(), loaded.clone());
        }
        Ok(loaded)
    }

    /// Computes one action per observation on a blocking thread.
    pub async fn act_with(
        &self,
        policy: Arc<LoadedPolicy>,
        observations: Vec<Vec<f32>>,
        options: &ActRequestOptions,
    ) -> Result<Vec<Served>, ApiError> {
        let base = options.resolve()?;
        for (i, o) in observations.iter().enumerate() {
            policy.validate(o).map_err(|e| {
                let m = ApiError::from(e).message;
                ApiError::invalid(if observations.len() > 1 {
                    format!("observation {i}: {m}")
                } else {
                    m
                })
            })?;
        }
        let _slot = self.infer_slots.clone().try_acquire_owned().map_err(|_| {
            ApiError::new(
                Code::ResourceExhausted,
                format!(
                    "inference is at its limit (inference.max_concurrent = {})",
                    self.config.inference.max_concurrent
                ),
            )
        })?;
        let id = policy.manifest.id.clone();
        let out = tokio::task::spawn_blocking(move || {
            observations
                .iter()
                .enumerate()
                .map(|(i, o)| {
                    let t = Instant::now();
                    let opts = ActOptions {
                        seed: base.seed.wrapping_add(i as u64),
                        ..base
                    };
                    let output = policy.act(o, &opts);
                    (output, t.elapsed().as_micros() as u64)
                })
                .collect::<Vec<_>>()
        })
        .await
        .map_err(|e| ApiError::internal(e.to_string()))?;
        for (o, _) in &out {
            if let Some(b) = o.branch {
                metrics::counter!("warden_act_branch_total", "policy" => id.clone(), "branch" => b.as_str())
                    .increment(1);
            }
        }
        Ok(out
            .into_iter()
            .map(|(output, latency_us)| Served {
                policy: id.clone(),
                output,
                latency_us,
            })
            .collect())
    }

    pub async fn act(
        &self,
        policy: &str,
        observation: Vec<f32>,
        options: &ActRequestOptions,
    ) -> Result<Served, ApiError> {
        let p = self.policy_runtime(policy).await?;
        let mut v = self.act_with(p, vec![observation], options).await?;
        v.pop().ok_or_else(|| ApiError::internal("no action computed"))
    }
}
