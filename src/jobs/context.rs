//! The `TrainContext` a worker hands its trainer. It runs on the trainer's blocking thread and
//! reaches the (async) database through the runtime handle.

use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::Instant;

use crate::algo::{Progress, Stop, TrainContext, TrainError};
use crate::service::Warden;
use crate::service::jobs::now_ms;
use crate::store::{CheckpointRow, Claim, MetricRow, new_id, now_rfc3339};

/// Stop flag values shared between the worker, its heartbeat and the trainer.
pub const RUN: u8 = 0;

pub fn stop_code(s: Stop) -> u8 {
    match s {
        Stop::Cancelled => 1,
        Stop::Shutdown => 2,
        Stop::LeaseLost => 3,
    }
}

pub fn stop_of(code: u8) -> Option<Stop> {
    match code {
        1 => Some(Stop::Cancelled),
        2 => Some(Stop::Shutdown),
        3 => Some(Stop::LeaseLost),
        _ => None,
    }
}

pub struct JobContext {
    pub warden: Arc<Warden>,
    pub rt: tokio::runtime::Handle,
    pub job_id: String,
    /// The fencing token every write of this attempt carries.
    pub claim: Claim,
    pub attempt: u32,
    pub device: burn::tensor::Device,
    pub stop: Arc<AtomicU8>,
    last_flush: Option<Instant>,
    last_phase: String,
    /// (time, step) of the first report of this attempt and phase: throughput baseline.
    rate_start: Option<(Instant, u64)>,
    /// The job's algorithm (a metrics label) and when the current phase was first reported.
    algorithm: String,
    phase_started: Option<Instant>,
    /// The attempt's span (current where the context is made: the worker's `job` span), and
    /// the running phase's child of it. The trainer's thread enters neither, so they are
    /// carried here rather than taken from the thread.
    attempt_span: tracing::Span,
    phase_span: Option<tracing::Span>,
}

impl JobContext {
    pub fn new(
        warden: Arc<Warden>,
        rt: tokio::runtime::Handle,
        job_id: String,
        owner: String,
        attempt: u32,
        stop: Arc<AtomicU8>,
        algorithm: &str,
    ) -> Self {
        let device = warden.config.compute.backend.device();
        let claim = Claim {
            job_id: job_id.clone(),
            owner,
            attempt: i64::from(attempt),
        };
        Self {
            warden,
            rt,
            job_id,
            claim,
            attempt,
            device,
            stop,
            last_flush: None,
            last_phase: String::new(),
            rate_start: None,
            algorithm: algorithm.to_string(),
            phase_started: None,
            attempt_span: tracing::Span::current(),
            phase_span: None,
        }
    }

    /// The attempt's span, for events and for the trainer's own work.
    pub fn span(&self) -> &tracing::Span {
        self.phase_span.as_ref().unwrap_or(&self.attempt_span)
    }

    /// Records how long the phase that just ended (or this attempt's last one) ran.
    fn end_phase(&mut self) {
        if let Some(t) = self.phase_started.take() {
            let labels = [
                ("algorithm", self.algorithm.clone()),
                ("phase", self.last_phase.clone()),
            ];
            metrics::histogram!("warden_job_phase_seconds", &labels).record(t.elapsed().as_secs_f64());
        }
        // Dropping the span ends it.
        self.phase_span = None;
    }

    fn event(&self, kind: &str, data: serde_json::Value) {
        tracing::info!(parent: self.span(), event = kind, data = %data, "job event");
        let res = self.rt.block_on(
            self.warden
                .db
                .insert_event(&self.claim, &now_rfc3339(), kind, &data.to_string()),
        );
        match res {
            Ok(true) => {}
            Ok(false) => {
                tracing::warn!(job_id = %self.job_id, kind, "event not recorded: this attempt no longer holds the job")
            }
            Err(e) => tracing::warn!(job_id = %self.job_id, error = %e, "could not record a job event"),
        }
    }

    /// Keeps the newest `keep` non-final checkpoints and every final one.
    fn retain(&self) {
        let keep = self.warden.config.jobs.keep_checkpoints as usize;
        let Ok(rows) = self.rt.block_on(self.warden.db.checkpoints(&self.job_id)) else {
            return;
        };
        for old in rows.iter().filter(|c| !c.is_final).skip(keep) {
            if matches!(
                self.rt.block_on(self.warden.db.delete_checkpoint(&self.claim, &old.id)),
                Ok(true)
            ) {
                self.warden.blobs.remove_file(std::path::Path::new(&old.path));
            }
        }
    }
}

impl TrainContext for JobContext {
    fn device(&self) -> burn::tensor::Device {
        self.device.clone()
    }

    fn attempt(&self) -> u32 {
        self.attempt
    }

    fn report(&mut self, p: &Progress) {
        let now = Instant::now();
        if p.phase != self.last_phase {
            self.rate_start = None;
            self.end_phase();
            self.phase_started = Some(now);
            self.phase_span = Some(tracing::info_span!(
                parent: &self.attempt_span,
                "job.phase",
                phase = %p.phase,
                otel.name = %format!("job.phase {}", p.phase),
            ));
        }
        let (t0, s0) = *self.rate_start.get_or_insert((now, p.step));
        let secs = now.duration_since(t0).as_secs_f64();
        let rate = if secs > 0.0 && p.step > s0 {
            (p.step - s0) as f64 / secs
        } else {
            0.0
        };
        let eta = if rate > 0.0 {
            Some(p.total.saturating_sub(p.step) as f64 / rate)
        } else {
            None
        };
        let interval = std::time::Duration::from_millis(self.warden.config.jobs.progress_interval_ms);
        let due = self.last_flush.is_none_or(|t| now.duration_since(t) >= interval)
            || p.phase != self.last_phase
            || p.step >= p.total;
        self.last_phase = p.phase.clone();
        if !due {
            return;
        }
        self.last_flush = Some(now);
        let progress = crate::service::jobs::ProgressReport {
            phase: p.phase.clone(),
            step: p.step,
            total: p.total,
            scalars: p
                .scalars
                .iter()
                .map(|(k, v)| (k.clone(), v.is_finite().then_some(*v)))
                .collect(),
            steps_per_sec: rate,
            eta_secs: eta,
        };
        let progress = serde_json::to_string(&progress).unwrap_or_default();
        let ms = now_ms();
        let mut rows: Vec<MetricRow> = p
            .scalars
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, v)| MetricRow {
                phase: p.phase.clone(),
                step: p.step as i64,
                name: k.clone(),
                value: *v,
                at_ms: ms,
            })
            .collect();
        if rate > 0.0 {
            rows.push(MetricRow {
                phase: p.phase.clone(),
                step: p.step as i64,
                name: "steps_per_sec".into(),
                value: rate,
                at_ms: ms,
            });
        }
        let db = &self.warden.db;
        let res = self
            .rt
            .block_on(db.record_progress(&self.claim, &progress, &rows, ms, &now_rfc3339()));
        match res {
            Ok(true) => {}
            Ok(false) => {
                tracing::warn!(job_id = %self.job_id, "progress not stored: this attempt no longer holds the job")
            }
            Err(e) => tracing::warn!(job_id = %self.job_id, error = %e, "could not store progress"),
        }
    }

    fn stop_requested(&self) -> Option<Stop> {
        stop_of(self.stop.load(Ordering::Relaxed))
    }

    fn save_checkpoint(&mut self, phase: &str, step: u64, data: Vec<u8>, is_final: bool) -> Result<(), TrainError> {
        let started = Instant::now();
        let (path, sha256) = self
            .warden
            .blobs
            .write_checkpoint(&self.job_id, step, &data)
            .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        let row = CheckpointRow {
            id: new_id("ckpt_"),
            job_id: self.job_id.clone(),
            phase: phase.to_string(),
            step: step as i64,
            path: path.display().to_string(),
            sha256: sha256.clone(),
            size_bytes: data.len() as i64,
            is_final,
            created_at: now_rfc3339(),
        };
        let held = self
            .rt
            .block_on(self.warden.db.insert_checkpoint(&self.claim, &row))
            .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        metrics::histogram!("warden_checkpoint_write_seconds").record(started.elapsed().as_secs_f64());
        if !held {
            // Another attempt owns the job: its checkpoints are the ones that count.
            self.warden.blobs.remove_file(&path);
            return Err(TrainError::Stopped(Stop::LeaseLost));
        }
        self.event(
            "checkpoint",
            serde_json::json!({"id": row.id, "phase": phase, "step": step, "sha256": sha256, "final": is_final}),
        );
        self.retain();
        Ok(())
    }

    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        let rows = self
            .rt
            .block_on(self.warden.db.checkpoints(&self.job_id))
            .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        for c in rows {
            match self
                .warden
                .blobs
                .read_checkpoint(std::path::Path::new(&c.path), &c.sha256)
            {
                Ok(bytes) => {
                    tracing::info!(job_id = %self.job_id, step = c.step, "resuming from checkpoint");
                    self.event(
                        "resumed",
                        serde_json::json!({"checkpoint": c.id, "phase": c.phase, "step": c.step}),
                    );
                    return Ok(Some(bytes));
                }
                Err(problem) => {
                    tracing::warn!(job_id = %self.job_id, checkpoint = %c.id, %problem, "corrupt checkpoint skipped");
                    self.event(
                        "checkpoint_corrupt",
                        serde_json::json!({"checkpoint": c.id, "step": c.step, "problem": problem}),
                    );
                }
            }
        }
        Ok(None)
    }
}

impl Drop for JobContext {
    fn drop(&mut self) {
        self.end_phase();
    }
}

pub fn new_stop() -> Arc<AtomicU8> {
    Arc::new(AtomicU8::new(RUN))
}
