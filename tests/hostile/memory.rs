//! A decompression bomb: a few megabytes of zstd MCAP that decode to ~330 MB of columns. With
//! `datasets.max_decoded_bytes` set to 64 MiB the upload is refused with 413 naming the key,
//! nothing is stored, and the process's peak RSS grows by less than the limit plus 256 MiB.
//! Alone in its test binary so that no other test's allocations enter the measurement.

#[path = "../common/mod.rs"]
mod common;

use std::io::Cursor;

use common::*;
use warden::dataset::write::{Layout, TransitionWriter};
use warden::pb;

const LIMIT: u64 = 64 << 20;
const OBS_DIM: usize = 4096;
const TRANSITIONS: u32 = 10_000;

/// Written one message at a time, so that building the file holds only its compressed bytes.
fn bomb() -> Vec<u8> {
    let d = declared(box_space(OBS_DIM), box_space(1));
    let mut w =
        TransitionWriter::new(Cursor::new(Vec::new()), "/warden/transitions", &d, Layout::default()).expect("writer");
    let mut t = pb::Transition {
        observation: vec![0.0; OBS_DIM],
        next_observation: vec![0.0; OBS_DIM],
        action: vec![0.0],
        ..Default::default()
    };
    for s in 0..TRANSITIONS {
        t.step = s;
        t.timeout = s + 1 == TRANSITIONS;
        w.write(&t).expect("write");
    }
    w.finish().expect("finish").into_inner()
}

fn status_kib(field: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    s.lines()
        .find_map(|l| l.strip_prefix(field))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("field")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_decompression_bomb_is_refused_within_bounded_memory() {
    let server = TestServer::start_with(|c| c.datasets.max_decoded_bytes = LIMIT).await;
    let bytes = bomb();
    let file_kib = bytes.len() >> 10;
    let decoded = u64::from(TRANSITIONS) * (8 + 4 + 4 * (2 * OBS_DIM as u64 + 1) + 4 + 4 + 2);
    assert!(
        decoded > 4 * LIMIT && (bytes.len() as u64) < LIMIT / 8,
        "{} bytes",
        bytes.len()
    );
    // Peak RSS from here on ("5" resets VmHWM to the current RSS).
    std::fs::write("/proc/self/clear_refs", "5").expect("reset the peak RSS");
    let base = status_kib("VmRSS:");
    let (status, v) = server.upload("bomb", bytes, Some(&server.admin)).await;
    let peak = status_kib("VmHWM:");
    let grown_mib = peak.saturating_sub(base) as f64 / 1024.0;
    eprintln!(
        "decoded size {} MiB, file {} KiB, limit {} MiB: status {status}, peak RSS grew {grown_mib:.0} MiB",
        decoded >> 20,
        file_kib,
        LIMIT >> 20
    );
    assert_eq!(status, 413, "{v}");
    assert_eq!(v["error"]["code"], "payload_too_large", "{v}");
    let msg = v["error"]["message"].as_str().unwrap_or_default();
    assert!(
        msg.contains("datasets.max_decoded_bytes") && msg.contains("message "),
        "{msg}"
    );
    assert!(
        grown_mib < ((LIMIT >> 20) + 256) as f64,
        "peak RSS grew {grown_mib:.0} MiB (limit {} MiB + 256)",
        LIMIT >> 20
    );
    assert_eq!(server.stored_entries(), (0, 0), "nothing stored");
    let (_, list) = server.get_json("/v1/datasets").await;
    assert_eq!(list["datasets"].as_array().map(Vec::len), Some(0), "{list}");
}
