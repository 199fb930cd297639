//! The trainer process (`warden __trainer`, started by a worker): reads the job from stdin,
//! trains, and sends progress, checkpoints and the policy back on stdout. It writes nothing
//! itself — the worker stores everything under its lease — and exits when stdin closes (its
//! worker is gone).

use std::io::{BufReader, BufWriter, Stdout};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::mpsc;

use super::context::stop_of;
use super::pipe::{FromChild, StartSpec, ToChild, read_frame, write_frame};
use crate::algo::{Progress, Stop, TrainContext, TrainError, registry};
use crate::dataset::columnar;

/// Exit status when the worker went away mid-run.
const ORPHANED: i32 = 3;

struct PipeContext {
    out: BufWriter<Stdout>,
    replies: mpsc::Receiver<(ToChild, Vec<u8>)>,
    stop: Arc<AtomicU8>,
    device: burn::tensor::Device,
    attempt: u32,
}

impl PipeContext {
    fn send(&mut self, msg: &FromChild, blob: &[u8]) -> Result<(), TrainError> {
        write_frame(&mut self.out, msg, blob).map_err(|e| TrainError::Compute(format!("writing to the worker: {e}")))
    }

    fn reply(&mut self) -> Result<(ToChild, Vec<u8>), TrainError> {
        self.replies
            .recv()
            .map_err(|_| TrainError::Compute("the worker closed the pipe".into()))
    }
}

impl TrainContext for PipeContext {
    fn device(&self) -> burn::tensor::Device {
        self.device.clone()
    }
    fn attempt(&self) -> u32 {
        self.attempt
    }
    fn report(&mut self, p: &Progress) {
        if let Err(e) = self.send(&FromChild::Report(p.clone()), &[]) {
            tracing::warn!(error = %e, "progress not sent");
        }
    }
    fn stop_requested(&self) -> Option<Stop> {
        stop_of(self.stop.load(Ordering::Relaxed))
    }
    fn save_checkpoint(&mut self, phase: &str, step: u64, data: Vec<u8>, is_final: bool) -> Result<(), TrainError> {
        let msg = FromChild::Save {
            phase: phase.to_string(),
            step,
            is_final,
        };
        self.send(&msg, &data)?;
        match self.reply()? {
            (ToChild::Saved { error: None }, _) => Ok(()),
            (ToChild::Saved { error: Some(e) }, _) => Err(e),
            (other, _) => Err(TrainError::Compute(format!(
                "unexpected answer to a checkpoint: {other:?}"
            ))),
        }
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        self.send(&FromChild::Load, &[])?;
        match self.reply()? {
            (ToChild::Loaded { error: Some(e), .. }, _) => Err(e),
            (ToChild::Loaded { found, .. }, blob) => Ok(found.then_some(blob)),
            (other, _) => Err(TrainError::Compute(format!("unexpected answer to a resume: {other:?}"))),
        }
    }
}

/// Runs one job from stdin to stdout. Errors are for the worker's log (stderr); the job's own
/// outcome, failure included, goes back as a frame.
pub fn run() -> Result<(), String> {
    let mut input = BufReader::new(std::io::stdin());
    let spec: StartSpec = match read_frame(&mut input) {
        Ok(Some((ToChild::Start(spec), _))) => *spec,
        Ok(other) => return Err(format!("expected the job first, got {other:?}")),
        Err(e) => return Err(format!("reading the job: {e}")),
    };
    let telemetry = crate::telemetry::init_trainer(spec.trace.as_ref().map(|t| &t.telemetry));
    let result = run_job(spec, input, &telemetry);
    // Spans are flushed before the process exits (an orphaned trainer exits without them).
    telemetry.shutdown();
    result
}

fn run_job(
    spec: StartSpec,
    mut input: BufReader<std::io::Stdin>,
    telemetry: &crate::telemetry::TrainerTelemetry,
) -> Result<(), String> {
    if let Some(limit) = spec.address_space_limit {
        // Past this, allocations fail here (and abort this process), not on the worker's host.
        rlimit::setrlimit(rlimit::Resource::AS, limit, limit).map_err(|e| format!("setting the memory limit: {e}"))?;
    }
    let stop = Arc::new(AtomicU8::new(0));
    // Set once the outcome is sent: the worker then closes the pipe, and this process still
    // has its spans to flush.
    let answered = Arc::new(AtomicBool::new(false));
    let (tx, replies) = mpsc::channel();
    {
        let stop = stop.clone();
        let answered = answered.clone();
        std::thread::spawn(move || {
            loop {
                match read_frame::<ToChild>(&mut input) {
                    Ok(Some((ToChild::Stop { code }, _))) => stop.store(code, Ordering::Relaxed),
                    Ok(Some(reply)) => {
                        if tx.send(reply).is_err() {
                            return;
                        }
                    }
                    Ok(None) | Err(_) if answered.load(Ordering::SeqCst) => return,
                    // The worker is gone: nothing this process computes can be stored.
                    Ok(None) | Err(_) => std::process::exit(ORPHANED),
                }
            }
        });
    }
    // Under the worker's attempt span when it is traced: the process's own share of the attempt.
    let span = tracing::info_span!(
        "trainer",
        job_id = %spec.job_id,
        algorithm = %spec.algorithm,
        attempt = spec.attempt,
        otel.name = "trainer.process",
        process.pid = std::process::id(),
        peak_rss_bytes = tracing::field::Empty,
        otel.status_code = tracing::field::Empty,
    );
    if let Some(t) = &spec.trace {
        telemetry.adopt(&span, &t.context);
    }
    let _span = span.enter();
    let mut ctx = PipeContext {
        out: BufWriter::new(std::io::stdout()),
        replies,
        stop,
        device: spec.backend.device(),
        attempt: spec.attempt,
    };
    let outcome = train(&spec, &mut ctx);
    let peak_rss = peak_rss_bytes();
    if let Some(rss) = peak_rss {
        span.record("peak_rss_bytes", rss);
    }
    if let Err(e) = &outcome {
        span.record("otel.status_code", "error");
        tracing::warn!(error = %e, "training failed");
    }
    // Before the last frame: the worker closes the pipe as soon as it has it.
    answered.store(true, Ordering::SeqCst);
    let sent = match outcome {
        Ok(o) => o
            .artifact
            .files
            .iter()
            .try_for_each(|(name, bytes)| ctx.send(&FromChild::File { name: name.clone() }, bytes))
            .and_then(|()| {
                ctx.send(
                    &FromChild::Done {
                        result: o.result,
                        serving: o.artifact.serving,
                        peak_rss_bytes: peak_rss,
                    },
                    &[],
                )
            }),
        Err(e) => ctx.send(&FromChild::Failed(e), &[]),
    };
    sent.map_err(|e| e.to_string())
}

fn train(spec: &StartSpec, ctx: &mut PipeContext) -> Result<crate::algo::TrainOutcome, TrainError> {
    let trainer = registry::trainer(&spec.algorithm, &spec.config, spec.seed).map_err(TrainError::from)?;
    let dataset = tracing::info_span!("trainer.load_dataset")
        .in_scope(|| columnar::load(&spec.dataset))
        .map_err(|e| TrainError::Data(e.to_string()))?;
    trainer.run(&dataset, ctx)
}

/// VmHWM of this process, from /proc/self/status.
fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}
