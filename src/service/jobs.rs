//! Job submission and inspection (the queue itself is `store::db`, the runner `jobs::worker`).

use std::collections::BTreeMap;

use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::Warden;
use crate::algo::{memory, registry};
use crate::error::{ApiError, Code};
use crate::store::{JobFilter, JobRow, new_id, now_rfc3339};

/// `POST /v1/jobs` body.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobSubmission {
    /// `sdqc`, `fisor`, `copo`, `bc`, `bc-safe`, … or `eval` (docs/jobs.md).
    pub algorithm: String,
    /// The dataset to train on (every algorithm but `eval`).
    pub dataset: Option<String>,
    /// The algorithm's config; omitted keys take their defaults (docs/algorithms/).
    #[serde(default)]
    #[schema(value_type = Object)]
    pub config: Value,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub priority: i32,
    pub max_attempts: Option<u32>,
    pub idempotency_key: Option<String>,
}

/// A job's latest progress report, as stored in its record's `progress` (written by the job
/// runner, read back by the gRPC API's typed `JobProgress`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProgressReport {
    pub phase: String,
    pub step: u64,
    pub total: u64,
    /// Losses and other scalars; a value that is not finite is stored as null.
    pub scalars: BTreeMap<String, Option<f64>>,
    /// Steps per second over the current attempt's reports of this phase (0 before the second).
    pub steps_per_sec: f64,
    pub eta_secs: Option<f64>,
}

/// A job as the API reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobRecord {
    pub id: String,
    pub algorithm: String,
    pub dataset: Option<String>,
    /// `queued`, `running`, `succeeded`, `failed` or `cancelled`.
    pub state: String,
    /// Latest progress: phase, step, total, scalars, steps_per_sec, eta_secs.
    #[schema(value_type = Option<Object>)]
    pub progress: Option<Value>,
    pub attempts: i64,
    pub max_attempts: i64,
    pub error: Option<String>,
    /// The policy artifact this job produced (once succeeded).
    pub policy: Option<String>,
    /// The algorithm's result summary (docs/algorithms/).
    #[schema(value_type = Option<Object>)]
    pub result: Option<Value>,
    /// The config with every default filled in.
    #[schema(value_type = Object)]
    pub config: Value,
    pub seed: u64,
    pub priority: i64,
    pub idempotency_key: Option<String>,
    pub cancel_requested: bool,
    /// The worker holding the job's lease while it runs.
    pub worker: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
}

/// One point of a job's metric series.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct MetricPoint {
    pub phase: String,
    pub step: i64,
    pub value: f64,
    /// Unix time in milliseconds.
    pub at_ms: i64,
}

/// A stored checkpoint of a job.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CheckpointInfo {
    pub id: String,
    pub phase: String,
    pub step: i64,
    pub sha256: String,
    pub size_bytes: i64,
    /// The job's last checkpoint (kept whatever `jobs.keep_checkpoints` says).
    #[serde(rename = "final")]
    pub is_final: bool,
    pub created_at: String,
}

pub const STATES: [&str; 5] = ["queued", "running", "succeeded", "failed", "cancelled"];

pub fn is_terminal(state: &str) -> bool {
    matches!(state, "succeeded" | "failed" | "cancelled")
}

impl From<&JobRow> for JobRecord {
    fn from(j: &JobRow) -> Self {
        let parse = |s: &Option<String>| s.as_deref().and_then(|t| serde_json::from_str(t).ok());
        JobRecord {
            id: j.id.clone(),
            algorithm: j.algorithm.clone(),
            dataset: j.dataset_id.clone(),
            state: j.state.clone(),
            progress: parse(&j.progress),
            attempts: j.attempts,
            max_attempts: j.max_attempts,
            error: j.error.clone(),
            policy: j.policy_id.clone(),
            result: parse(&j.result),
            config: serde_json::from_str(&j.config).unwrap_or(Value::Null),
            seed: j.seed as u64,
            priority: j.priority,
            idempotency_key: j.idempotency_key.clone(),
            cancel_requested: j.cancel_requested,
            worker: if j.state == "running" {
                j.lease_owner.clone()
            } else {
                None
            },
            created_at: j.created_at.clone(),
            started_at: j.started_at.clone(),
            finished_at: j.finished_at.clone(),
        }
    }
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

impl Warden {
    /// Refuses a job whose estimated memory exceeds `jobs.max_job_memory_bytes`.
    fn check_memory(
        &self,
        algorithm: &str,
        config: &Value,
        d: &super::datasets::DatasetRecord,
    ) -> Result<(), ApiError> {
        let estimate =
            memory::estimate(algorithm, config, &d.shape()).map_err(|e| ApiError::invalid(format!("config: {e}")))?;
        let limit = self.config.jobs.job_memory_limit();
        if estimate.total() > limit {
            return Err(ApiError::invalid(format!(
                "this job would need about {} of memory on dataset {} ({} transitions), above the limit of {} (jobs.max_job_memory_bytes); use a smaller model, batch or dataset",
                estimate.describe(),
                d.id,
                d.transitions,
                memory::human(limit)
            )));
        }
        Ok(())
    }

    /// Validates and queues a job. Returns the record and whether it is new (false: the
    /// idempotency key matched an earlier submission, whose record is returned).
    pub async fn submit_job(&self, s: JobSubmission) -> Result<(JobRecord, bool), ApiError> {
        let mut config =
            registry::validate(&s.algorithm, &s.config).map_err(|e| ApiError::invalid(format!("config: {e}")))?;
        if s.algorithm == registry::EVAL {
            // An alias is resolved now, so the job evaluates what the alias meant at submission.
            let asked = config["target_policy"].as_str().unwrap_or_default().to_string();
            if asked.starts_with(registry::CHECKPOINT_PREFIX) {
                // A checkpoint: it must exist and hold a complete policy.
                self.checkpoint_target(&asked).await?;
            } else {
                let id = self.resolve_policy(&asked).await?;
                self.db
                    .policy(&id)
                    .await?
                    .ok_or_else(|| ApiError::not_found(format!("no policy with id `{id}`")))?;
                if id != asked {
                    config["requested"] = serde_json::Value::String(asked);
                }
                config["target_policy"] = serde_json::Value::String(id);
            }
        }
        if registry::needs_dataset(&s.algorithm) {
            let id = s
                .dataset
                .as_deref()
                .ok_or_else(|| ApiError::invalid(format!("`dataset` is required for `{}`", s.algorithm)))?;
            let dataset = self.get_dataset(id).await?;
            self.check_memory(&s.algorithm, &config, &dataset)?;
        }
        let max_attempts = s.max_attempts.unwrap_or(self.config.jobs.default_max_attempts);
        if !(1..=100).contains(&max_attempts) {
            return Err(ApiError::invalid(format!(
                "`max_attempts`: {max_attempts} is outside [1, 100]"
            )));
        }
        if let Some(k) = &s.idempotency_key
            && (k.is_empty() || k.len() > 200)
        {
            return Err(ApiError::invalid("`idempotency_key` must be 1-200 characters"));
        }
        let row = JobRow {
            id: new_id("job_"),
            algorithm: s.algorithm.clone(),
            dataset_id: s.dataset.clone(),
            config: config.to_string(),
            seed: s.seed as i64,
            priority: i64::from(s.priority),
            max_attempts: i64::from(max_attempts),
            attempts: 0,
            idempotency_key: s.idempotency_key.clone(),
            state: "queued".into(),
            cancel_requested: false,
            lease_owner: None,
            lease_expires_ms: None,
            not_before_ms: 0,
            progress: None,
            error: None,
            result: None,
            policy_id: None,
            created_at: now_rfc3339(),
            started_at: None,
            finished_at: None,
            updated_ms: now_ms(),
            traceparent: crate::telemetry::trace_context::headers_of(&tracing::Span::current()).remove("traceparent"),
        };
        let (stored, created) = self.db.insert_job(&row).await?;
        if created {
            tracing::info!(job_id = %stored.id, algorithm = %stored.algorithm, "job queued");
            self.job_notify.notify_waiters();
        } else if stored.algorithm != s.algorithm
            || stored.dataset_id != s.dataset
            || stored.config != row.config
            || stored.seed != row.seed
        {
            return Err(ApiError::new(
                Code::Conflict,
                format!(
                    "idempotency key already used by job `{}` with a different submission",
                    stored.id
                ),
            ));
        }
        Ok((JobRecord::from(&stored), created))
    }

    pub async fn get_job(&self, id: &str) -> Result<JobRecord, ApiError> {
        let j = self
            .db
            .job(id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no job with id `{id}`")))?;
        Ok(JobRecord::from(&j))
    }

    pub async fn list_jobs(
        &self,
        state: Option<String>,
        algorithm: Option<String>,
        limit: Option<u32>,
        cursor: Option<String>,
    ) -> Result<(Vec<JobRecord>, Option<String>), ApiError> {
        if let Some(s) = &state
            && !STATES.contains(&s.as_str())
        {
            return Err(ApiError::invalid(format!(
                "`state`: `{s}` is not one of {}",
                STATES.join(", ")
            )));
        }
        let limit = self.page_size(limit);
        let rows = self
            .db
            .jobs(&JobFilter {
                state,
                algorithm,
                cursor: cursor.filter(|c| !c.is_empty()),
                limit: limit + 1,
            })
            .await?;
        let more = rows.len() > limit as usize;
        let records: Vec<JobRecord> = rows.iter().take(limit as usize).map(JobRecord::from).collect();
        let next = if more {
            records.last().map(|r| r.id.clone())
        } else {
            None
        };
        Ok((records, next))
    }

    /// Cancels a job: queued jobs at once; running ones at their next training step.
    pub async fn cancel_job(&self, id: &str) -> Result<JobRecord, ApiError> {
        let before = self
            .db
            .job(id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no job with id `{id}`")))?;
        if is_terminal(&before.state) {
            return Err(ApiError::new(
                Code::Conflict,
                format!("job `{id}` already {}", before.state),
            ));
        }
        let after = self
            .db
            .cancel_job(id, now_ms(), &now_rfc3339())
            .await?
            .ok_or_else(|| ApiError::not_found(id.to_string()))?;
        // A job running in this process stops within one step; others see the flag on their
        // next heartbeat.
        self.signal_running(id, crate::algo::Stop::Cancelled);
        tracing::info!(job_id = %id, state = %after.state, "cancel requested");
        Ok(JobRecord::from(&after))
    }

    pub async fn job_events(&self, id: &str, after: i64) -> Result<Vec<crate::store::EventRow>, ApiError> {
        Ok(self.db.events_after(id, after).await?)
    }

    /// The stored metric series of a job, grouped by name.
    pub async fn job_metrics(&self, id: &str) -> Result<BTreeMap<String, Vec<MetricPoint>>, ApiError> {
        self.get_job(id).await?;
        let mut out: BTreeMap<String, Vec<MetricPoint>> = BTreeMap::new();
        for m in self.db.metrics(id).await? {
            out.entry(m.name).or_default().push(MetricPoint {
                phase: m.phase,
                step: m.step,
                value: m.value,
                at_ms: m.at_ms,
            });
        }
        Ok(out)
    }

    pub async fn job_checkpoints(&self, id: &str) -> Result<Vec<CheckpointInfo>, ApiError> {
        self.get_job(id).await?;
        let rows = self.db.checkpoints(id).await?;
        Ok(rows
            .into_iter()
            .map(|c| CheckpointInfo {
                id: c.id,
                phase: c.phase,
                step: c.step,
                sha256: c.sha256,
                size_bytes: c.size_bytes,
                is_final: c.is_final,
                created_at: c.created_at,
            })
            .collect())
    }

    pub async fn list_policies(
        &self,
        limit: Option<u32>,
        cursor: Option<String>,
    ) -> Result<(Vec<Value>, Option<String>), ApiError> {
        let limit = self.page_size(limit);
        let rows = self
            .db
            .policies(cursor.as_deref().filter(|c| !c.is_empty()), limit + 1)
            .await?;
        let more = rows.len() > limit as usize;
        let items: Vec<Value> = rows
            .iter()
            .take(limit as usize)
            .map(|p| serde_json::from_str(&p.manifest).unwrap_or(Value::Null))
            .collect();
        let next = if more {
            rows.get(limit as usize - 1).map(|p| p.id.clone())
        } else {
            None
        };
        Ok((items, next))
    }

    /// A policy's manifest, by id or alias.
    pub async fn get_policy(&self, id_or_alias: &str) -> Result<Value, ApiError> {
        let id = &self.resolve_policy(id_or_alias).await?;
        let p = self
            .db
            .policy(id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no policy with id `{id}`")))?;
        serde_json::from_str(&p.manifest).map_err(|e| ApiError::internal(e.to_string()))
    }
}

/// One item of a job watch: a stored event, or the end with the final record.
#[derive(Debug, Clone)]
pub enum WatchItem {
    Event(crate::store::EventRow),
    End(Box<JobRecord>),
}

impl Warden {
    /// Every event of a job after `after`, then new ones as they are stored, then `End` once
    /// the job is final. Reads the database, so it follows jobs run by any worker process; it
    /// waits for the database's commit signal (this process's commits; other processes' through
    /// LISTEN/NOTIFY on PostgreSQL and `PRAGMA data_version` on SQLite) and re-reads every
    /// [`WATCH_FALLBACK`] regardless. At most `server.max_watchers` at once: beyond, 429.
    pub fn watch_job(
        self: &std::sync::Arc<Self>,
        id: String,
        after: i64,
    ) -> Result<impl futures_util::Stream<Item = Result<WatchItem, ApiError>> + Send + 'static, ApiError> {
        let permit = self.watch_slots.clone().try_acquire_owned().map_err(|_| {
            ApiError::new(
                Code::ResourceExhausted,
                format!(
                    "too many open job watchers (server.max_watchers = {}); retry later",
                    self.config.server.max_watchers
                ),
            )
        })?;
        let signal = self.db.event_signal();
        let state = Watch {
            w: self.clone(),
            id,
            last: after,
            done: false,
            signal,
            _permit: permit,
        };
        Ok(futures_util::stream::unfold(state, |mut st| async move {
            if st.done {
                return None;
            }
            loop {
                st.signal.borrow_and_update();
                // Read the job before its events: a final state is committed together with its
                // event, so every event up to the final one is visible to the read below.
                let final_job = match st.w.get_job(&st.id).await {
                    Ok(j) => Some(j).filter(|j| is_terminal(&j.state)),
                    Err(e) => {
                        st.done = true;
                        return Some((vec![Err(e)], st));
                    }
                };
                let events = match st.w.job_events(&st.id, st.last).await {
                    Ok(e) => e,
                    Err(e) => {
                        st.done = true;
                        return Some((vec![Err(e)], st));
                    }
                };
                if let Some(l) = events.last() {
                    st.last = l.id;
                    return Some((events.into_iter().map(|e| Ok(WatchItem::Event(e))).collect(), st));
                }
                if let Some(j) = final_job {
                    st.done = true;
                    return Some((vec![Ok(WatchItem::End(Box::new(j)))], st));
                }
                tokio::select! {
                    _ = st.signal.changed() => {}
                    () = tokio::time::sleep(WATCH_FALLBACK) => {}
                }
            }
        })
        .flat_map(futures_util::stream::iter))
    }
}

/// How often a watcher re-reads without a commit signal (a safety net: signals carry it).
pub const WATCH_FALLBACK: std::time::Duration = std::time::Duration::from_secs(5);

struct Watch {
    w: std::sync::Arc<Warden>,
    id: String,
    last: i64,
    done: bool,
    signal: tokio::sync::watch::Receiver<u64>,
    /// Held while the stream is open (`server.max_watchers`).
    _permit: tokio::sync::OwnedSemaphorePermit,
}
