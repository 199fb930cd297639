//! The trainer process (`warden __trainer`, started by a worker): reads the job from stdin,
//! trains, and sends progress, checkpoints and the policy back on stdout. It writes nothing
//! itself — the worker stores everything under its lease — and exits when stdin closes (its
//! worker is gone).

use std::io::{BufReader, BufWriter, Stdout};
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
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
        Ok(Some((ToChild::Start(spec), _))) => spec,
        Ok(other) => return Err(format!("expected the job first, got {other:?}")),
        Err(e) => return Err(format!("reading the job: {e}")),
    };
    if let Some(limit) = spec.address_space_limit {
        // Past this, allocations fail here (and abort this process), not on the worker's host.
        rlimit::setrlimit(rlimit::Resource::AS, limit, limit).map_err(|e| format!("setting the memory limit: {e}"))?;
    }
    let stop = Arc::new(AtomicU8::new(0));
    let (tx, replies) = mpsc::channel();
    {
        let stop = stop.clone();
        std::thread::spawn(move || {
            loop {
                match read_frame::<ToChild>(&mut input) {
                    Ok(Some((ToChild::Stop { code }, _))) => stop.store(code, Ordering::Relaxed),
                    Ok(Some(reply)) => {
                        if tx.send(reply).is_err() {
                            return;
                        }
                    }
                    // The worker is gone: nothing this process computes can be stored.
                    Ok(None) | Err(_) => std::process::exit(ORPHANED),
                }
            }
        });
    }
    let _span = tracing::info_span!("trainer", job_id = %spec.job_id, algorithm = %spec.algorithm).entered();
    let mut ctx = PipeContext {
        out: BufWriter::new(std::io::stdout()),
        replies,
        stop,
        device: spec.backend.device(),
        attempt: spec.attempt,
    };
    let outcome = train(&spec, &mut ctx);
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
                        peak_rss_bytes: peak_rss_bytes(),
                    },
                    &[],
                )
            }),
        Err(e) => ctx.send(&FromChild::Failed(e), &[]),
    };
    sent.map_err(|e| e.to_string())
}

fn train(spec: &StartSpec, ctx: &mut PipeContext) -> Result<crate::algo::TrainOutcome, TrainError> {
    let trainer = registry::trainer(&spec.algorithm, &spec.config, spec.seed).map_err(TrainError::Config)?;
    let dataset = columnar::load(&spec.dataset).map_err(|e| TrainError::Data(e.to_string()))?;
    trainer.run(&dataset, ctx)
}

/// VmHWM of this process, from /proc/self/status.
fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}
