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

/// An alias after a move or a rollback.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct AliasMoved {
    pub name: String,
    /// The policy it points at now.
    pub policy: String,
    /// The policy it pointed at before (null for a new alias).
    pub previous: Option<String>,
}

/// An alias and its moves, newest first.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct AliasInfo {
    pub name: String,
    pub policy: String,
    pub history: Vec<AliasChange>,
}

/// One move of an alias.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct AliasChange {
    pub policy: String,
    pub previous: Option<String>,
    pub at: String,
}

/// Every alias.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct AliasList {
    pub aliases: Vec<AliasEntry>,
}

#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct AliasEntry {
    pub name: String,
    pub policy: String,
    pub updated_at: String,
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
    /// What a checkpoint id refers to: its row, its job, and the job's config cut at it.
    pub async fn checkpoint_target(
        &self,
        id: &str,
    ) -> Result<(crate::store::CheckpointRow, crate::store::JobRow, serde_json::Value), ApiError> {
        let row = self.db.checkpoint(id).await?.ok_or_else(|| {
            ApiError::not_found(format!(
                "no checkpoint with id `{id}` (it may have been pruned: jobs.keep_checkpoints)"
            ))
        })?;
        let job = self
            .db
            .job(&row.job_id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("checkpoint `{id}`: its job `{}` is gone", row.job_id)))?;
        let config: serde_json::Value = serde_json::from_str(&job.config)
            .map_err(|e| ApiError::internal(format!("job {}: stored config: {e}", job.id)))?;
        let cut = crate::algo::registry::truncate_at_checkpoint(&job.algorithm, &config, &row.phase, row.step as u64)
            .map_err(|e| ApiError::invalid(format!("checkpoint `{id}`: {e}")))?;
        Ok((row, job, cut))
    }

    /// A checkpoint as a served policy: the trainer resumed from it with its budget cut there
    /// builds the artifact (`jobs::replay`), which is then loaded like any policy and cached.
    /// Counted against `inference.max_concurrent`: it runs the trainer.
    async fn checkpoint_runtime(&self, id: &str) -> Result<LoadedPolicy, ApiError> {
        let _slot = self.infer_slot(id)?;
        let (row, job, cut) = self.checkpoint_target(id).await?;
        let dataset_id = job
            .dataset_id
            .clone()
            .ok_or_else(|| ApiError::invalid(format!("checkpoint `{id}`: its job has no dataset")))?;
        let dataset = self.load_dataset(&dataset_id).await?;
        let bytes = self
            .blobs
            .read_checkpoint(std::path::Path::new(&row.path), &row.sha256)
            .map_err(|e| ApiError::internal(format!("checkpoint `{id}`: {e}")))?;
        let device = self.config.compute.backend.device();
        let backend = self.config.compute.backend;
        let (engine, threads) = (self.config.inference.engine, self.config.inference.candidate_threads);
        let ckpt = id.to_string();
        let loaded = tokio::task::spawn_blocking(move || -> Result<LoadedPolicy, String> {
            let outcome = crate::jobs::replay::outcome_at_checkpoint(
                &job.algorithm,
                &cut,
                job.seed as u64,
                &dataset,
                bytes,
                device.clone(),
            )
            .map_err(|e| e.to_string())?;
            let manifest = crate::jobs::manifest_for(
                &ckpt,
                &job.algorithm,
                cut,
                job.seed as u64,
                Some(job.id.clone()),
                Some(dataset_id),
                dataset.content_hash(),
                (dataset.observation_space.clone(), dataset.action_space.clone()),
                &outcome,
                backend,
            );
            let tmp = tempfile::tempdir().map_err(|e| e.to_string())?;
            let dir = tmp.path().join("artifact");
            crate::policy::artifact::write_dir(&dir, manifest, &outcome.artifact.files).map_err(|e| e.to_string())?;
            LoadedPolicy::load_dir(&dir, &device)
                .map(|p| p.with_engine(engine).with_candidate_threads(threads))
                .map_err(|e| e.to_string())
        })
        .await
        .map_err(|e| ApiError::internal(e.to_string()))?
        .map_err(|e| ApiError::invalid(format!("checkpoint `{id}`: {e}")))?;
        Ok(loaded)
    }

    /// The loaded policy with this id or alias (loaded once, then cached). A checkpoint id
    /// (`ckpt_…`) is turned into a policy first (evaluation jobs).
    pub async fn policy_runtime(&self, id_or_alias: &str) -> Result<Arc<LoadedPolicy>, ApiError> {
        if id_or_alias.starts_with(crate::algo::registry::CHECKPOINT_PREFIX) {
            return self
                .policy_cache
                .get_or_load(id_or_alias, || self.checkpoint_runtime(id_or_alias))
                .await;
        }
        let id = &self.resolve_policy(id_or_alias).await?;
        self.policy_cache.get_or_load(id, || self.load_policy(id)).await
    }

    /// Loads a registered policy's artifact from the data directory.
    async fn load_policy(&self, id: &str) -> Result<LoadedPolicy, ApiError> {
        self.db
            .policy(id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no policy with id `{id}`")))?;
        let dir = self.blobs.policy_dir(id);
        let device = self.config.compute.backend.device();
        let (engine, threads) = (self.config.inference.engine, self.config.inference.candidate_threads);
        let loaded = tokio::task::spawn_blocking(move || {
            LoadedPolicy::load_dir(&dir, &device).map(|p| p.with_engine(engine).with_candidate_threads(threads))
        })
        .await
        .map_err(|e| ApiError::internal(e.to_string()))??;
        Ok(loaded)
    }

    /// Computes one action per observation on a blocking thread.
    /// `requested` is what the call named (an alias or an id): the metrics' `policy` label.
    pub async fn act_with(
        &self,
        requested: &str,
        policy: Arc<LoadedPolicy>,
        observations: Vec<Vec<f32>>,
        options: &ActRequestOptions,
        traced: bool,
    ) -> Result<Vec<Served>, ApiError> {
        let base = options.resolve()?;
        self.check_call_size(&policy, observations.len(), base.candidates)?;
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
        let id = policy.manifest.id.clone();
        // An untraced step (ActStream's sampling) still counts in the metrics below.
        let span = if !traced {
            tracing::Span::none()
        } else {
            tracing::info_span!(
            "policy.act",
            policy = %id,
            requested = %requested,
            observations = observations.len(),
            candidates = base.candidates,
            branch = tracing::field::Empty,
            queue_us = tracing::field::Empty,
            compute_us = tracing::field::Empty,
            )
        };
        let label = self.policy_labels.label(requested, &id);
        let _slot = self.infer_slot(&label)?;
        // Queue time: admission to the start of compute on a blocking thread.
        let queued = Instant::now();
        let queue_label = label.clone();
        let (wait, out) = tokio::task::spawn_blocking(move || {
            let wait = queued.elapsed();
            metrics::histogram!("warden_act_queue_seconds", "policy" => queue_label).record(wait.as_secs_f64());
            let out = observations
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
                .collect::<Vec<_>>();
            (wait, out)
        })
        .await
        .map_err(|e| ApiError::internal(e.to_string()))?;
        span.record("queue_us", wait.as_micros() as u64);
        span.record("compute_us", out.iter().map(|(_, us)| us).sum::<u64>());
        if let Some(b) = out.first().and_then(|(o, _)| o.branch) {
            span.record("branch", b.as_str());
        }
        for (o, us) in &out {
            metrics::histogram!("warden_act_compute_seconds", "policy" => label.clone()).record(*us as f64 / 1e6);
            // How close the served states are to the safety boundary (SDQC, FISOR).
            if let Some(v) = o.v_h_low {
                metrics::histogram!("warden_act_v_h_low", "policy" => label.clone()).record(f64::from(v));
            }
            if let Some(v) = o.v_h_up {
                metrics::histogram!("warden_act_v_h_up", "policy" => label.clone()).record(f64::from(v));
            }
            if let Some(b) = o.branch {
                metrics::counter!("warden_act_branch_total", "policy" => label.clone(), "branch" => b.as_str())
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

    /// One of the `inference.max_concurrent` compute permits, or 429 at once.
    fn infer_slot(&self, policy: &str) -> Result<tokio::sync::OwnedSemaphorePermit, ApiError> {
        self.infer_slots.clone().try_acquire_owned().map_err(|_| {
            metrics::counter!("warden_act_rejected_total", "policy" => policy.to_string(), "reason" => "overload")
                .increment(1);
            ApiError::new(
                Code::ResourceExhausted,
                format!(
                    "inference is at its limit (inference.max_concurrent = {})",
                    self.config.inference.max_concurrent
                ),
            )
        })
    }

    /// Refuses a call above `inference.max_batch` observations or `max_batch_candidates`
    /// observations × candidates, before any compute.
    fn check_call_size(&self, policy: &LoadedPolicy, batch: usize, candidates: Option<usize>) -> Result<(), ApiError> {
        let limits = &self.config.inference;
        if batch > limits.max_batch {
            return Err(ApiError::invalid(format!(
                "{batch} observations in one call; the limit is {} (inference.max_batch)",
                limits.max_batch
            )));
        }
        let per = policy.candidates_per_action(candidates);
        let total = batch.saturating_mul(per);
        if total > limits.max_batch_candidates {
            return Err(ApiError::invalid(format!(
                "{batch} observations × {per} candidates = {total} in one call; the limit is {} (inference.max_batch_candidates)",
                limits.max_batch_candidates
            )));
        }
        Ok(())
    }

    pub async fn act(
        &self,
        policy: &str,
        observation: Vec<f32>,
        options: &ActRequestOptions,
    ) -> Result<Served, ApiError> {
        let p = self.policy_runtime(policy).await?;
        let mut v = self.act_with(policy, p, vec![observation], options, true).await?;
        v.pop().ok_or_else(|| ApiError::internal("no action computed"))
    }
}

/// Prefix of policy ids; alias names may not start with it, so `id_or_alias` is unambiguous.
pub const POLICY_PREFIX: &str = "pol_";

fn check_alias_name(name: &str) -> Result<(), ApiError> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with(POLICY_PREFIX)
        && name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || "-_.".contains(c));
    if !ok {
        return Err(ApiError::invalid(format!(
            "alias `{name}`: 1-64 characters of a-z, 0-9, '-', '_', '.', not starting with `{POLICY_PREFIX}`"
        )));
    }
    Ok(())
}

/// A valid observation of the space (box midpoints, discrete 0) for warm-up calls.
fn neutral_observation(space: &crate::dataset::Space) -> Vec<f32> {
    match space {
        crate::dataset::Space::Box { low, high } => low
            .iter()
            .zip(high)
            .map(|(l, h)| {
                if l.is_finite() && h.is_finite() {
                    ((l + h) / 2.0) as f32
                } else {
                    0.0f64.clamp(*l, *h) as f32
                }
            })
            .collect(),
        crate::dataset::Space::Discrete { .. } => vec![0.0],
    }
}

impl Warden {
    /// A policy id, or the id an alias points at.
    pub async fn resolve_policy(&self, id_or_alias: &str) -> Result<String, ApiError> {
        if id_or_alias.starts_with(POLICY_PREFIX) {
            return Ok(id_or_alias.to_string());
        }
        self.db
            .alias(id_or_alias)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no policy or alias named `{id_or_alias}`")))
    }

    /// Points an alias at a policy: loads and warms it first (a few forward passes), then
    /// switches in one transaction. If loading fails the alias does not move. Requests already
    /// running finish on the policy they resolved.
    pub async fn move_alias(&self, name: &str, policy_id: &str) -> Result<AliasMoved, ApiError> {
        check_alias_name(name)?;
        let id = self.resolve_policy(policy_id).await?;
        self.load_and_warm(&id).await?;
        let previous = self.db.move_alias(name, &id, &crate::store::now_rfc3339()).await?;
        self.pin_alias_targets().await?;
        tracing::info!(alias = %name, policy = %id, previous = ?previous, "alias moved");
        Ok(AliasMoved {
            name: name.to_string(),
            policy: id,
            previous,
        })
    }

    /// Keeps every alias's target loaded whatever `inference.max_loaded_policies` says.
    pub async fn pin_alias_targets(&self) -> Result<(), ApiError> {
        let targets = self.db.aliases().await?.into_iter().map(|(_, p, _)| p).collect();
        self.policy_cache.set_pinned(targets);
        Ok(())
    }

    /// Loads a policy into the cache and runs a few forward passes (first-call costs —
    /// allocation, kernel selection — are paid here, not by a control loop).
    pub async fn load_and_warm(&self, id_or_alias: &str) -> Result<String, ApiError> {
        let policy = self.policy_runtime(id_or_alias).await?;
        let id = policy.manifest.id.clone();
        tokio::task::spawn_blocking(move || {
            let obs = neutral_observation(&policy.manifest.observation_space);
            for seed in 0..3 {
                policy.act(
                    &obs,
                    &crate::policy::runtime::ActOptions {
                        seed,
                        ..Default::default()
                    },
                );
            }
        })
        .await
        .map_err(|e| ApiError::internal(format!("warm-up failed: {e}")))?;
        Ok(id)
    }

    /// Loads and warms `inference.startup_aliases`, retrying every 2 s until all are ready
    /// (an alias may be created after the start). `/readyz` reports the pending ones.
    pub async fn warm_startup_aliases(self: std::sync::Arc<Self>) {
        loop {
            let pending: Vec<String> = match self.startup_pending.lock() {
                Ok(p) => p.keys().cloned().collect(),
                Err(_) => return,
            };
            if pending.is_empty() {
                tracing::info!("startup aliases loaded and warm");
                return;
            }
            if let Err(e) = self.pin_alias_targets().await {
                tracing::warn!(error = %e, "could not read the aliases to keep their targets loaded");
            }
            for alias in pending {
                let outcome = self.load_and_warm(&alias).await;
                if let Ok(mut p) = self.startup_pending.lock() {
                    match outcome {
                        Ok(id) => {
                            tracing::info!(alias = %alias, policy = %id, "startup alias warm");
                            p.remove(&alias);
                        }
                        Err(e) => {
                            p.insert(alias.clone(), e.message.clone());
                        }
                    }
                }
            }
            tokio::time::sleep(std::time::Duration::from_secs(2)).await;
        }
    }

    /// Startup aliases still pending, with why.
    pub fn startup_not_ready(&self) -> std::collections::BTreeMap<String, String> {
        self.startup_pending.lock().map(|p| p.clone()).unwrap_or_default()
    }

    /// Moves an alias back to where it pointed before its latest move.
    pub async fn rollback_alias(&self, name: &str) -> Result<AliasMoved, ApiError> {
        let history = self.db.alias_history(name).await?;
        let latest = history
            .first()
            .ok_or_else(|| ApiError::not_found(format!("no alias named `{name}`")))?;
        let previous = latest.previous.clone().ok_or_else(|| {
            ApiError::new(
                Code::Conflict,
                format!("alias `{name}` has no earlier target to roll back to"),
            )
        })?;
        self.move_alias(name, &previous).await
    }

    pub async fn alias_info(&self, name: &str) -> Result<AliasInfo, ApiError> {
        let policy = self
            .db
            .alias(name)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no alias named `{name}`")))?;
        let history = self
            .db
            .alias_history(name)
            .await?
            .into_iter()
            .map(|m| AliasChange {
                policy: m.policy_id,
                previous: m.previous,
                at: m.at,
            })
            .collect();
        Ok(AliasInfo {
            name: name.to_string(),
            policy,
            history,
        })
    }

    pub async fn list_aliases(&self) -> Result<AliasList, ApiError> {
        let aliases = self
            .db
            .aliases()
            .await?
            .into_iter()
            .map(|(name, policy, updated_at)| AliasEntry {
                name,
                policy,
                updated_at,
            })
            .collect();
        Ok(AliasList { aliases })
    }
}

impl Warden {
    /// Registers an artifact directory made by `warden train --out` (or exported elsewhere):
    /// verifies every file, checks that it loads, copies it into the data directory. Importing
    /// the same artifact again is a no-op.
    pub async fn import_policy(&self, dir: &std::path::Path) -> Result<crate::policy::artifact::Manifest, ApiError> {
        let src = dir.to_path_buf();
        let device = self.config.compute.backend.device();
        let loaded = tokio::task::spawn_blocking(move || LoadedPolicy::load_dir(&src, &device))
            .await
            .map_err(|e| ApiError::internal(e.to_string()))?
            .map_err(|e| ApiError::invalid(e.to_string()))?;
        // `load_dir` has checked that the id and every file name are safe as paths.
        let m = loaded.manifest.clone();
        if !m.id.starts_with(POLICY_PREFIX) {
            return Err(ApiError::invalid(format!(
                "manifest id `{}` is not a policy id (`{POLICY_PREFIX}` and 32 lowercase hex digits)",
                m.id
            )));
        }
        if let Some(existing) = self.db.policy(&m.id).await? {
            let same: Option<crate::policy::artifact::Manifest> = serde_json::from_str(&existing.manifest).ok();
            if same.as_ref().map(|e| &e.files) == Some(&m.files) {
                return Ok(m);
            }
            return Err(ApiError::new(
                Code::Conflict,
                format!("a different policy with id `{}` exists", m.id),
            ));
        }
        let (_, files) = crate::policy::artifact::read_dir(dir).map_err(|e| ApiError::invalid(e.to_string()))?;
        let target = self.blobs.policy_dir(&m.id);
        let manifest = m.clone();
        let written =
            tokio::task::spawn_blocking(move || crate::policy::artifact::write_dir(&target, manifest, &files))
                .await
                .map_err(|e| ApiError::internal(e.to_string()))?
                .map_err(|e| ApiError::internal(e.to_string()))?;
        let row = crate::store::PolicyRow {
            id: written.id.clone(),
            job_id: written.job_id.clone(),
            algorithm: written.algorithm.clone(),
            dataset_id: written.dataset_id.clone(),
            manifest: serde_json::to_string(&written).map_err(|e| ApiError::internal(e.to_string()))?,
            created_at: written.created_at.clone(),
        };
        self.db.insert_policy(&row).await?;
        Ok(written)
    }

    /// Writes a registered policy's artifact (verified) to a new directory.
    pub async fn export_policy(
        &self,
        id_or_alias: &str,
        out: &std::path::Path,
    ) -> Result<crate::policy::artifact::Manifest, ApiError> {
        let id = self.resolve_policy(id_or_alias).await?;
        self.db
            .policy(&id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no policy with id `{id}`")))?;
        let src = self.blobs.policy_dir(&id);
        let out = out.to_path_buf();
        tokio::task::spawn_blocking(move || {
            let (m, files) = crate::policy::artifact::read_dir(&src)?;
            crate::policy::artifact::write_dir(&out, m, &files)
        })
        .await
        .map_err(|e| ApiError::internal(e.to_string()))?
        .map_err(|e| ApiError::invalid(e.to_string()))
    }
}
