//! The worker ↔ trainer-process protocol: the `TrainContext` calls and the trainer's answer as
//! frames over the child's stdin / stdout. A frame is a JSON header and an optional blob (a
//! checkpoint, a weight file), each length-prefixed (u32 LE, u64 LE) so blobs travel as bytes.

use std::io::{self, Read, Write};
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::algo::{ComputeBackend, Progress, TrainError};

/// Largest header accepted (a progress report or an error message).
const MAX_HEADER: u32 = 16 << 20;

/// The job as the trainer process needs it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StartSpec {
    pub job_id: String,
    pub algorithm: String,
    pub config: Value,
    pub seed: u64,
    pub attempt: u32,
    pub backend: ComputeBackend,
    /// The dataset's columnar file.
    pub dataset: PathBuf,
    /// The process's address-space limit (bytes), set before the dataset is loaded.
    pub address_space_limit: Option<u64>,
    /// Span export for the trainer process, when its worker exports spans.
    #[serde(default)]
    pub trace: Option<ChildTrace>,
}

/// Where the trainer process exports its spans, and the attempt span they belong under.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ChildTrace {
    pub telemetry: crate::config::TelemetryConfig,
    /// The attempt span's `traceparent` / `tracestate`.
    pub context: std::collections::HashMap<String, String>,
}

/// Worker → trainer.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "msg", rename_all = "snake_case")]
pub enum ToChild {
    Start(Box<StartSpec>),
    /// A stop code (`context::stop_code`).
    Stop {
        code: u8,
    },
    /// The answer to `Save`.
    Saved {
        error: Option<TrainError>,
    },
    /// The answer to `Load`; the blob is the checkpoint when `found`.
    Loaded {
        found: bool,
        error: Option<TrainError>,
    },
}

/// Trainer → worker.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "msg", rename_all = "snake_case")]
pub enum FromChild {
    Report(Progress),
    /// A checkpoint (the blob); answered by `Saved`.
    Save {
        phase: String,
        step: u64,
        is_final: bool,
    },
    /// Asks for the newest intact checkpoint; answered by `Loaded`.
    Load,
    /// One weight file of the finished policy (the blob).
    File {
        name: String,
    },
    /// The trainer finished; its files were sent before.
    Done {
        result: Value,
        serving: Value,
        /// The process's peak resident memory (VmHWM), where the kernel reports it.
        peak_rss_bytes: Option<u64>,
    },
    Failed(TrainError),
}

pub fn write_frame<M: Serialize>(w: &mut impl Write, msg: &M, blob: &[u8]) -> io::Result<()> {
    let header = serde_json::to_vec(msg).map_err(io::Error::other)?;
    let len = u32::try_from(header.len()).map_err(io::Error::other)?;
    w.write_all(&len.to_le_bytes())?;
    w.write_all(&header)?;
    w.write_all(&(blob.len() as u64).to_le_bytes())?;
    w.write_all(blob)?;
    w.flush()
}

/// The next frame; `None` at a clean end of the stream (the other side closed it).
pub fn read_frame<M: for<'de> Deserialize<'de>>(r: &mut impl Read) -> io::Result<Option<(M, Vec<u8>)>> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes(len);
    if len > MAX_HEADER {
        return Err(io::Error::other(format!("frame header of {len} bytes")));
    }
    let mut header = vec![0u8; len as usize];
    r.read_exact(&mut header)?;
    let msg = serde_json::from_slice(&header).map_err(io::Error::other)?;
    let mut blob_len = [0u8; 8];
    r.read_exact(&mut blob_len)?;
    let blob_len = usize::try_from(u64::from_le_bytes(blob_len)).map_err(io::Error::other)?;
    let mut blob = Vec::new();
    // Grown as it arrives: a corrupt length cannot reserve memory that never comes.
    r.take(blob_len as u64).read_to_end(&mut blob)?;
    if blob.len() != blob_len {
        return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "frame blob cut short"));
    }
    Ok(Some((msg, blob)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_a_cut_stream_is_an_error() {
        let mut buf = Vec::new();
        let msg = FromChild::Save {
            phase: "p".into(),
            step: 7,
            is_final: false,
        };
        write_frame(&mut buf, &msg, &[1, 2, 3]).unwrap();
        write_frame(&mut buf, &FromChild::Failed(TrainError::Injected(3)), &[]).unwrap();
        let mut r = &buf[..];
        let (m, blob): (FromChild, _) = read_frame(&mut r).unwrap().unwrap();
        assert!(matches!(m, FromChild::Save { step: 7, .. }));
        assert_eq!(blob, vec![1, 2, 3]);
        let (m, _): (FromChild, _) = read_frame(&mut r).unwrap().unwrap();
        assert!(matches!(m, FromChild::Failed(TrainError::Injected(3))));
        assert!(read_frame::<FromChild>(&mut r).unwrap().is_none());
        let cut = &buf[..buf.len() - 30];
        let mut r = cut;
        read_frame::<FromChild>(&mut r).unwrap();
        assert!(read_frame::<FromChild>(&mut r).is_err());
    }
}
