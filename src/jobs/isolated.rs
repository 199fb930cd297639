//! The worker's side of a trainer process: starts `warden __trainer`, hands it the job, serves
//! its `TrainContext` calls through the worker's own [`JobContext`] (so every write stays fenced
//! by the worker's lease) and turns a death without an answer into an error that says how it
//! died and what it last logged.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter};
use std::os::unix::process::ExitStatusExt;
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::context::JobContext;
use super::pipe::{FromChild, StartSpec, ToChild, read_frame, write_frame};
use crate::algo::{Artifact, TrainContext, TrainError, TrainOutcome};

/// Last lines of the trainer's log kept for the error message.
const TAIL_LINES: usize = 12;
/// How often the stop flag is passed on to the trainer.
const STOP_POLL: Duration = Duration::from_millis(100);
/// After a stop is passed on, how long the trainer has to checkpoint and answer before it is
/// killed.
const STOP_GRACE: Duration = Duration::from_secs(60);
/// Address space beyond the job's memory limit: thread stacks and allocator arenas are
/// reserved, not used.
pub const ADDRESS_SPACE_HEADROOM: u64 = 2 << 30;

/// Runs `spec` in a child process of `program`; blocks (call it on a blocking thread).
pub fn run(program: &str, spec: StartSpec, ctx: &mut JobContext) -> Result<TrainOutcome, TrainError> {
    let spawn_err = |e: std::io::Error| TrainError::Compute(format!("starting the trainer process `{program}`: {e}"));
    let mut child = Command::new(program)
        .arg("__trainer")
        .env("RUST_BACKTRACE", "0")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(spawn_err)?;
    let (Some(stdin), Some(stdout), Some(stderr)) = (child.stdin.take(), child.stdout.take(), child.stderr.take())
    else {
        let _ = child.kill();
        return Err(TrainError::Compute("the trainer process has no pipes".into()));
    };
    let pid = child.id();
    tracing::info!(pid, "trainer process started");
    let tail = Arc::new(Mutex::new(VecDeque::new()));
    let logger = spawn_log_reader(stderr, tail.clone(), ctx.job_id.clone());
    let stdin = Arc::new(Mutex::new(BufWriter::new(stdin)));
    let child = Arc::new(Mutex::new(child));
    let done = Arc::new(AtomicBool::new(false));
    // A child that cannot take its job has died: reading its stdout below ends at once, and
    // its exit status says why.
    if let Err(e) = send(&stdin, &ToChild::Start(Box::new(spec)), &[]) {
        tracing::warn!(error = %e, "the trainer process did not take its job");
    }
    let stopper = spawn_stop_relay(ctx.stop.clone(), stdin.clone(), child.clone(), done.clone());

    let answer = serve(&mut BufReader::new(stdout), &stdin, ctx);
    done.store(true, Ordering::Relaxed);
    let _ = stopper.join();
    drop(stdin);
    let status = lock(&child).wait();
    let _ = logger.join();
    match answer {
        Some(outcome) => outcome,
        None => {
            let status = status.map_err(|e| TrainError::Compute(format!("waiting for the trainer process: {e}")))?;
            let lines: Vec<String> = lock(&tail).iter().cloned().collect();
            Err(TrainError::Crashed(describe_death(status, &lines)))
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn send(stdin: &Mutex<BufWriter<ChildStdin>>, msg: &ToChild, blob: &[u8]) -> Result<(), TrainError> {
    write_frame(&mut *lock(stdin), msg, blob)
        .map_err(|e| TrainError::Compute(format!("writing to the trainer process: {e}")))
}

/// Answers the trainer's calls until it sends its outcome; `None` when it died first.
fn serve(
    out: &mut impl std::io::Read,
    stdin: &Mutex<BufWriter<ChildStdin>>,
    ctx: &mut JobContext,
) -> Option<Result<TrainOutcome, TrainError>> {
    let mut files = Vec::new();
    loop {
        let (msg, blob) = match read_frame::<FromChild>(out) {
            Ok(Some(frame)) => frame,
            Ok(None) => return None,
            Err(e) => {
                tracing::warn!(error = %e, "unreadable frame from the trainer process");
                return None;
            }
        };
        // A failed answer means the trainer is gone; its exit status tells why.
        let answered = match msg {
            FromChild::Report(p) => {
                ctx.report(&p);
                Ok(())
            }
            FromChild::Save { phase, step, is_final } => {
                let error = ctx.save_checkpoint(&phase, step, blob, is_final).err();
                send(stdin, &ToChild::Saved { error }, &[])
            }
            FromChild::Load => match ctx.load_checkpoint() {
                Ok(found) => {
                    let reply = ToChild::Loaded {
                        found: found.is_some(),
                        error: None,
                    };
                    send(stdin, &reply, found.as_deref().unwrap_or_default())
                }
                Err(e) => send(
                    stdin,
                    &ToChild::Loaded {
                        found: false,
                        error: Some(e),
                    },
                    &[],
                ),
            },
            FromChild::File { name } => {
                files.push((name, blob));
                Ok(())
            }
            FromChild::Done {
                mut result,
                serving,
                peak_rss_bytes,
            } => {
                tracing::info!(peak_rss_bytes, "trainer process finished");
                if let (Some(r), Some(peak)) = (result.as_object_mut(), peak_rss_bytes) {
                    r.insert("trainer_peak_rss_bytes".into(), peak.into());
                }
                return Some(Ok(TrainOutcome {
                    artifact: Artifact { files, serving },
                    result,
                }));
            }
            FromChild::Failed(e) => return Some(Err(e)),
        };
        if answered.is_err() {
            return None;
        }
    }
}

/// Passes the stop flag on; kills the trainer when it has not answered `STOP_GRACE` later.
fn spawn_stop_relay(
    stop: Arc<std::sync::atomic::AtomicU8>,
    stdin: Arc<Mutex<BufWriter<ChildStdin>>>,
    child: Arc<Mutex<Child>>,
    done: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let (mut sent, mut since) = (0u8, None::<Instant>);
        while !done.load(Ordering::Relaxed) {
            let code = stop.load(Ordering::Relaxed);
            if code != sent && write_frame(&mut *lock(&stdin), &ToChild::Stop { code }, &[]).is_ok() {
                sent = code;
                since.get_or_insert_with(Instant::now);
            }
            if since.is_some_and(|t| t.elapsed() > STOP_GRACE) {
                tracing::warn!("the trainer process did not stop in time; killing it");
                let _ = lock(&child).kill();
                return;
            }
            std::thread::sleep(STOP_POLL);
        }
    })
}

/// Forwards the trainer's log lines to the worker's log and keeps the last few.
fn spawn_log_reader(
    stderr: std::process::ChildStderr,
    tail: Arc<Mutex<VecDeque<String>>>,
    job_id: String,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            tracing::info!(job_id = %job_id, target_process = "trainer", "{line}");
            let mut t = lock(&tail);
            if t.len() == TAIL_LINES {
                t.pop_front();
            }
            t.push_back(line);
        }
    })
}

/// "killed by signal 9 (SIGKILL: the kernel's OOM killer or an operator); last log lines: …".
pub fn describe_death(status: ExitStatus, lines: &[String]) -> String {
    let how = match (status.signal(), status.code()) {
        (Some(sig), _) => format!("killed by signal {sig} ({})", signal_meaning(sig)),
        (None, Some(code)) => format!("exited with status {code} before answering"),
        (None, None) => "ended without a status".to_string(),
    };
    if lines.is_empty() {
        format!("{how}; it logged nothing")
    } else {
        format!("{how}; its last log lines: {}", lines.join(" | "))
    }
}

fn signal_meaning(sig: i32) -> &'static str {
    match sig {
        6 => "SIGABRT: it aborted, e.g. an allocation beyond its memory limit failed",
        9 => "SIGKILL: the kernel's OOM killer or an operator",
        11 => "SIGSEGV: invalid memory access",
        7 => "SIGBUS: a mapped file changed or vanished",
        15 => "SIGTERM",
        _ => "see signal(7)",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_process_is_described_by_its_signal_and_last_lines() {
        let mut child = Command::new("sleep").arg("30").spawn().unwrap();
        child.kill().unwrap();
        let status = child.wait().unwrap();
        let text = describe_death(status, &["loading".into(), "step 3".into()]);
        assert!(
            text.starts_with("killed by signal 9 (SIGKILL: the kernel's OOM killer"),
            "{text}"
        );
        assert!(text.ends_with("its last log lines: loading | step 3"), "{text}");
        let status = Command::new("sh").args(["-c", "exit 7"]).status().unwrap();
        assert_eq!(
            describe_death(status, &[]),
            "exited with status 7 before answering; it logged nothing"
        );
    }
}
