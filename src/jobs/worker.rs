//! Worker tasks: claim → run the trainer in a child process or on a blocking thread (with
//! heartbeats) → finish, retry or release.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;

use super::context::{JobContext, new_stop, stop_code};
use super::isolated;
use super::pipe::{ChildTrace, StartSpec};
use crate::algo::{Stop, TrainError, TrainOutcome, memory, registry};
use crate::config::Isolation;
use crate::dataset::Space;
use crate::policy::artifact;
use crate::service::Warden;
use crate::service::jobs::now_ms;
use crate::store::{Claim, JobRow, PolicyRow, new_id, now_rfc3339};

/// A name for this process's workers, unique across hosts and restarts.
pub fn worker_name(index: u32) -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "host".into());
    format!(
        "{host}-{}-w{index}-{}",
        std::process::id(),
        &uuid::Uuid::now_v7().simple().to_string()[24..]
    )
}

/// Starts `count` worker tasks; they stop claiming when `shutdown` fires and give their
/// running jobs back (checkpointed) before their handles complete.
pub fn spawn_workers(warden: Arc<Warden>, count: u32, shutdown: CancellationToken) -> Vec<JoinHandle<()>> {
    (0..count)
        .map(|i| {
            let name = worker_name(i);
            let span = tracing::info_span!("worker", worker = %name);
            tokio::spawn(run_worker(warden.clone(), name, shutdown.clone()).instrument(span))
        })
        .collect()
}

async fn run_worker(warden: Arc<Warden>, owner: String, shutdown: CancellationToken) {
    tracing::info!("worker started");
    let cfg = warden.config.jobs.clone();
    while !shutdown.is_cancelled() {
        if let Ok(failed) = warden.db.fail_exhausted(&now_rfc3339()).await {
            for id in failed {
                tracing::warn!(job_id = %id, "job failed: its worker vanished on the last attempt");
            }
        }
        match warden.db.claim_job(&owner, cfg.lease_ms as i64, &now_rfc3339()).await {
            Ok(Some(job)) => {
                // A root span per attempt (not under the process-long worker span, whose trace
                // would never end), linked to the request that submitted the job.
                let span = tracing::info_span!(
                    parent: None,
                    "job",
                    worker = %owner,
                    job_id = %job.id,
                    algorithm = %job.algorithm,
                    attempt = job.attempts,
                    otel.name = "job.attempt",
                    trace_id = tracing::field::Empty,
                    span_id = tracing::field::Empty,
                );
                if let Some(tp) = &job.traceparent {
                    crate::telemetry::trace_context::link(&span, tp);
                }
                crate::telemetry::trace_context::record_ids(&span);
                execute(&warden, job, &owner, &shutdown).instrument(span).await;
            }
            Ok(None) => {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(cfg.poll_ms)) => {}
                    _ = warden.job_notify.notified() => {}
                    _ = shutdown.cancelled() => {}
                }
            }
            Err(e) => {
                tracing::error!(error = %e, "claiming a job failed");
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(cfg.poll_ms.max(1000))) => {}
                    _ = shutdown.cancelled() => {}
                }
            }
        }
    }
    tracing::info!("worker stopped");
}

async fn execute(warden: &Arc<Warden>, job: JobRow, owner: &str, shutdown: &CancellationToken) {
    let started = Instant::now();
    metrics::gauge!("warden_worker_busy").increment(1.0);
    tracing::info!("job claimed");
    let stop = new_stop();
    warden.register_running(&job.id, stop.clone());
    if job.cancel_requested {
        stop.store(stop_code(Stop::Cancelled), Ordering::Relaxed);
    }

    let claim = Claim {
        job_id: job.id.clone(),
        owner: owner.to_string(),
        attempt: job.attempts,
    };
    // Heartbeat: renew the lease, pick up cancellation from other processes, notice loss.
    let hb = {
        let (w, claim, stop) = (warden.clone(), claim.clone(), stop.clone());
        let (every, lease) = (warden.config.jobs.heartbeat_ms, warden.config.jobs.lease_ms);
        // Stop before the lease can lapse under us: one beat of margin.
        let give_up = Duration::from_millis(lease.saturating_sub(every));
        tokio::spawn(async move {
            let mut renewed = Instant::now();
            let lost = |stop: &std::sync::atomic::AtomicU8| {
                let _ = stop.compare_exchange(0, stop_code(Stop::LeaseLost), Ordering::Relaxed, Ordering::Relaxed);
            };
            loop {
                tokio::time::sleep(Duration::from_millis(every)).await;
                metrics::counter!("warden_worker_heartbeats_total").increment(1);
                match w.db.heartbeat(&claim, lease as i64).await {
                    Ok(None) => {
                        lost(&stop);
                        break;
                    }
                    Ok(Some(cancel)) => {
                        renewed = Instant::now();
                        if cancel {
                            let _ = stop.compare_exchange(
                                0,
                                stop_code(Stop::Cancelled),
                                Ordering::Relaxed,
                                Ordering::Relaxed,
                            );
                        }
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "heartbeat failed");
                        if renewed.elapsed() >= give_up {
                            tracing::error!("the lease could not be renewed in time; stopping the trainer");
                            lost(&stop);
                            break;
                        }
                    }
                }
            }
        })
    };
    // Shutdown: ask the trainer to checkpoint and give the job back.
    let on_shutdown = {
        let (token, stop) = (shutdown.clone(), stop.clone());
        tokio::spawn(async move {
            token.cancelled().await;
            let _ = stop.compare_exchange(0, stop_code(Stop::Shutdown), Ordering::Relaxed, Ordering::Relaxed);
        })
    };

    let outcome = if job.algorithm == registry::EVAL {
        run_eval(warden, &job, owner, stop.clone()).await
    } else {
        run_trainer(warden, &job, owner, stop.clone()).await
    };
    hb.abort();
    on_shutdown.abort();
    warden.unregister_running(&job.id);
    let secs = started.elapsed().as_secs_f64();
    finish(warden, &job, &claim, outcome, secs).await;
    metrics::gauge!("warden_worker_busy").decrement(1.0);
}

enum Outcome {
    Done {
        /// The trained policy, its artifact written, its row registered with the job's end
        /// (none for evaluation jobs).
        policy: Option<PolicyRow>,
        result: serde_json::Value,
    },
    Error(TrainError),
}

async fn run_trainer(
    warden: &Arc<Warden>,
    job: &JobRow,
    owner: &str,
    stop: Arc<std::sync::atomic::AtomicU8>,
) -> Outcome {
    let config: serde_json::Value = match serde_json::from_str(&job.config) {
        Ok(c) => c,
        Err(e) => return Outcome::Error(TrainError::Config(e.to_string())),
    };
    // Built here in both modes: a config the registry refuses fails before anything starts.
    let trainer = match registry::trainer(&job.algorithm, &config, job.seed as u64) {
        Ok(t) => t,
        Err(e) => return Outcome::Error(e.into()),
    };
    let Some(dataset_id) = job.dataset_id.clone() else {
        return Outcome::Error(TrainError::Data("this job has no dataset".into()));
    };
    let ctx = JobContext::new(
        warden.clone(),
        tokio::runtime::Handle::current(),
        job.id.clone(),
        owner.to_string(),
        job.attempts as u32,
        stop,
        &job.algorithm,
    );
    let trained = match warden.config.jobs.isolation {
        Isolation::Process => train_in_process(warden, job, &dataset_id, &config, ctx).await,
        Isolation::Thread => train_in_thread(warden, &dataset_id, trainer, ctx).await,
    };
    let (res, dataset_hash, (obs_space, act_space)) = match trained {
        Ok(t) => t,
        Err(e) => return Outcome::Error(e),
    };
    let outcome = match res {
        Ok(o) => o,
        Err(e) => return Outcome::Error(e),
    };
    // Register the policy artifact.
    let policy_id = new_id("pol_");
    let manifest = super::manifest_for(
        &policy_id,
        &job.algorithm,
        config,
        job.seed as u64,
        Some(job.id.clone()),
        job.dataset_id.clone(),
        dataset_hash,
        (obs_space, act_space),
        &outcome,
        warden.config.compute.backend,
    );
    let dir = warden.blobs.policy_dir(&policy_id);
    let files = outcome.artifact.files.clone();
    let written = tokio::task::spawn_blocking(move || artifact::write_dir(&dir, manifest, &files)).await;
    let manifest = match written {
        Ok(Ok(m)) => m,
        Ok(Err(e)) => return Outcome::Error(TrainError::Checkpoint(e.to_string())),
        Err(e) => return Outcome::Error(TrainError::Compute(e.to_string())),
    };
    let row = PolicyRow {
        id: policy_id.clone(),
        job_id: Some(job.id.clone()),
        algorithm: job.algorithm.clone(),
        dataset_id: job.dataset_id.clone(),
        manifest: serde_json::to_string(&manifest).unwrap_or_default(),
        created_at: manifest.created_at.clone(),
    };
    Outcome::Done {
        policy: Some(row),
        result: outcome.result,
    }
}

/// What a trainer run gives the worker: its outcome, the dataset's content hash and spaces.
type Trained = (Result<TrainOutcome, TrainError>, String, (Space, Space));

/// Trains on a blocking thread of this process (`jobs.isolation = "thread"`).
async fn train_in_thread(
    warden: &Arc<Warden>,
    dataset_id: &str,
    trainer: Box<dyn crate::algo::Trainer>,
    ctx: JobContext,
) -> Result<Trained, TrainError> {
    let dataset = warden
        .load_dataset(dataset_id)
        .await
        .map_err(|e| TrainError::Data(e.message))?;
    let hash = dataset.content_hash();
    // Training is CPU work: run it on a blocking thread, never on the async workers.
    let joined = tokio::task::spawn_blocking(move || {
        let mut ctx = ctx;
        // The trainer's own logs carry the job's fields (the blocking thread has no span).
        let span = ctx.span().clone();
        let res = span.in_scope(|| trainer.run(&dataset, &mut ctx));
        (res, (dataset.observation_space.clone(), dataset.action_space.clone()))
    })
    .await;
    match joined {
        Ok((res, spaces)) => Ok((res, hash, spaces)),
        Err(e) => Err(TrainError::Compute(format!("trainer thread panicked: {e}"))),
    }
}

/// The trainer process's span export: under the current (attempt) span, when it is traced.
fn child_trace(telemetry: &crate::config::TelemetryConfig) -> Option<ChildTrace> {
    let context = crate::telemetry::trace_context::headers_of(&tracing::Span::current());
    (!telemetry.otlp_endpoint.is_empty() && !context.is_empty()).then(|| ChildTrace {
        telemetry: telemetry.clone(),
        context,
    })
}

/// Trains in a child process (`jobs.isolation = "process"`): the dataset is loaded there, and
/// the worker serves its context calls from a blocking thread.
async fn train_in_process(
    warden: &Arc<Warden>,
    job: &JobRow,
    dataset_id: &str,
    config: &serde_json::Value,
    ctx: JobContext,
) -> Result<Trained, TrainError> {
    let record = warden
        .get_dataset(dataset_id)
        .await
        .map_err(|e| TrainError::Data(e.message))?;
    let cfg = &warden.config.jobs;
    let program = if cfg.trainer_program.is_empty() {
        std::env::current_exe()
            .map_err(|e| TrainError::Compute(format!("locating this executable for the trainer process: {e}")))?
            .display()
            .to_string()
    } else {
        cfg.trainer_program.clone()
    };
    let spec = StartSpec {
        job_id: job.id.clone(),
        algorithm: job.algorithm.clone(),
        config: config.clone(),
        seed: job.seed as u64,
        attempt: job.attempts as u32,
        backend: warden.config.compute.backend,
        dataset: warden.blobs.columns_path(dataset_id),
        address_space_limit: Some(cfg.job_memory_limit().saturating_add(isolated::ADDRESS_SPACE_HEADROOM)),
        trace: child_trace(&warden.config.telemetry),
    };
    let joined = tokio::task::spawn_blocking(move || {
        let mut ctx = ctx;
        isolated::run(&program, spec, &mut ctx)
    })
    .await;
    // What the submission check estimated, beside what the process used (`trainer_peak_rss_bytes`).
    let estimate = memory::estimate(&job.algorithm, config, &record.shape())
        .map(|e| e.total())
        .ok();
    let res = match joined {
        Ok(Ok(mut o)) => {
            if let (Some(r), Some(e)) = (o.result.as_object_mut(), estimate) {
                r.insert("memory_estimate_bytes".into(), e.into());
            }
            Ok(o)
        }
        Ok(Err(e)) => Err(e),
        Err(e) => return Err(TrainError::Compute(format!("trainer relay thread panicked: {e}"))),
    };
    Ok((
        res,
        record.content_hash,
        (record.observation_space, record.action_space),
    ))
}

/// An `eval` job: the policy is loaded through the serving cache and every action goes
/// through `LoadedPolicy::act`, exactly the endpoint's code path.
async fn run_eval(warden: &Arc<Warden>, job: &JobRow, owner: &str, stop: Arc<std::sync::atomic::AtomicU8>) -> Outcome {
    let config: serde_json::Value = match serde_json::from_str(&job.config) {
        Ok(c) => c,
        Err(e) => return Outcome::Error(TrainError::Config(e.to_string())),
    };
    let spec = match crate::env::eval::EvalSpec::parse(&config) {
        Ok((s, _)) => s,
        Err(e) => return Outcome::Error(TrainError::Config(e)),
    };
    let policy = match warden.policy_runtime(&spec.target_policy).await {
        Ok(p) => p,
        Err(e) => return Outcome::Error(TrainError::Data(e.message)),
    };
    let ctx = JobContext::new(
        warden.clone(),
        tokio::runtime::Handle::current(),
        job.id.clone(),
        owner.to_string(),
        job.attempts as u32,
        stop,
        &job.algorithm,
    );
    let (mcap, write_mcap) = (warden.blobs.rollouts_path(&job.id), spec.write_mcap);
    let joined = tokio::task::spawn_blocking(move || {
        let mut ctx = ctx;
        super::eval::run(&spec, &policy, &mut ctx, Some(&mcap))
    })
    .await;
    match joined {
        Ok(Ok(mut result)) => {
            if write_mcap {
                result["rollouts"] = serde_json::json!({"url": format!("/v1/jobs/{}/rollouts", job.id)});
            }
            Outcome::Done { policy: None, result }
        }
        Ok(Err(e)) => Outcome::Error(e),
        Err(e) => Outcome::Error(TrainError::Compute(format!("evaluation thread panicked: {e}"))),
    }
}

/// Records a trainer process death as a `trainer_crashed` event; returns the job's count of
/// them (deaths of every attempt count, so a job cannot crash-loop through its retries).
async fn record_crash(warden: &Arc<Warden>, claim: &Claim, msg: &str, at: &str) -> i64 {
    let data = serde_json::json!({"attempt": claim.attempt, "error": msg}).to_string();
    if let Err(e) = warden.db.insert_event(claim, at, "trainer_crashed", &data).await {
        tracing::warn!(error = %e, "could not record the trainer's death");
    }
    match warden.db.count_events(&claim.job_id, "trainer_crashed").await {
        Ok(n) => n,
        Err(e) => {
            tracing::warn!(error = %e, "could not count the trainer's deaths");
            1
        }
    }
}

async fn finish(warden: &Arc<Warden>, job: &JobRow, claim: &Claim, outcome: Outcome, secs: f64) {
    let (db, now, at) = (&warden.db, now_ms(), now_rfc3339());
    let labels = |state: &str| [("algorithm", job.algorithm.clone()), ("state", state.to_string())];
    let record = |state: &str| {
        metrics::histogram!("warden_job_attempt_duration_seconds", &labels(state)).record(secs);
        metrics::counter!("warden_job_attempts_total", &labels(state)).increment(1);
    };
    // Each state change and its event are written in one transaction.
    let res = match outcome {
        Outcome::Done { policy, result } => {
            record("succeeded");
            let policy_id = policy.as_ref().map(|p| p.id.clone());
            let ev = serde_json::json!({"state": "succeeded", "policy": policy_id}).to_string();
            let r = db
                .finish_job(
                    claim,
                    "succeeded",
                    None,
                    Some(&result.to_string()),
                    policy.as_ref(),
                    now,
                    &at,
                    &ev,
                )
                .await;
            match (&r, &policy_id) {
                (Ok(true), _) => tracing::info!(policy_id = ?policy_id, secs, "job succeeded"),
                // Not registered: the artifact must not outlive the refusal.
                (_, Some(id)) => warden.blobs.remove_policy_dir(id),
                _ => {}
            }
            r
        }
        Outcome::Error(TrainError::Stopped(Stop::Cancelled)) => {
            record("cancelled");
            tracing::info!("job cancelled");
            db.finish_job(
                claim,
                "cancelled",
                None,
                None,
                None,
                now,
                &at,
                r#"{"state":"cancelled"}"#,
            )
            .await
        }
        Outcome::Error(TrainError::Stopped(Stop::Shutdown)) => {
            record("released");
            tracing::info!("job checkpointed and released for another worker");
            db.release_job(claim, now, r#"{"state":"queued","reason":"worker shutdown"}"#)
                .await
        }
        Outcome::Error(TrainError::Stopped(Stop::LeaseLost)) => {
            record("lease_lost");
            metrics::counter!("warden_leases_lost_total").increment(1);
            tracing::warn!("lease lost: another worker owns the job now");
            Ok(true)
        }
        Outcome::Error(e) => {
            // Config and data errors are deterministic: retrying cannot help.
            let mut retryable = !matches!(e, TrainError::Config(_) | TrainError::Data(_));
            let mut msg = e.to_string();
            if matches!(e, TrainError::Crashed(_)) {
                let crashes = record_crash(warden, claim, &msg, &at).await;
                let max = warden.config.jobs.max_crashes;
                if crashes >= i64::from(max) {
                    retryable = false;
                    msg = format!("{msg} (trainer process death {crashes}; jobs.max_crashes is {max})");
                }
            }
            if retryable && job.attempts < job.max_attempts {
                record("retried");
                let backoff = warden
                    .config
                    .jobs
                    .retry_backoff_ms
                    .saturating_mul(1u64 << (job.attempts - 1).clamp(0, 20))
                    .min(600_000);
                tracing::warn!(error = %msg, backoff_ms = backoff, "attempt failed; will retry");
                let ev = serde_json::json!({"state": "queued", "error": msg, "retry_in_ms": backoff}).to_string();
                db.retry_job(claim, &msg, backoff as i64, &ev).await
            } else {
                record("failed");
                tracing::error!(error = %msg, "job failed");
                let ev = serde_json::json!({"state": "failed", "error": msg}).to_string();
                db.finish_job(claim, "failed", Some(&msg), None, None, now, &at, &ev)
                    .await
            }
        }
    };
    match res {
        Ok(true) => {}
        Ok(false) => tracing::warn!("the job's lease was lost before its end could be recorded"),
        Err(e) => tracing::error!(error = %e, "recording the job's end failed"),
    }
}
