//! Fuzzing the ingest decoder: 10,000 seeded mutations of valid MCAP files (bit flips,
//! truncations, huge length fields, chunk header fields, spliced bytes) across every layout the
//! contract allows. For each: no panic reaches the caller (the `mcap` reader's own overflow
//! panic on a malformed chunk is caught by the decoder and counted), the decoder's peak heap
//! stays under a bound, and every refusal is a client error (4xx) with a message. Alone in its
//! binary: it counts allocations.

#[path = "../common/mod.rs"]
mod common;

use std::alloc::{GlobalAlloc, Layout as AllocLayout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use common::*;
use rand::RngExt;
use warden::dataset::decode::{READER_PANIC, RECORD_LIMIT};
use warden::dataset::write::{Compression, Layout};
use warden::dataset::{Limits, decode_within};
use warden::error::{ApiError, Code};

struct Counting;
static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; only counters are added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: AllocLayout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = CURRENT.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: AllocLayout) {
        unsafe { System.dealloc(p, l) };
        CURRENT.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: AllocLayout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            if new >= l.size() {
                let now = CURRENT.fetch_add(new - l.size(), Ordering::Relaxed) + (new - l.size());
                PEAK.fetch_max(now, Ordering::Relaxed);
            } else {
                CURRENT.fetch_sub(l.size() - new, Ordering::Relaxed);
            }
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

const CASES: u64 = 10_000;
const SEED: u64 = 0x5EED_F022;
/// The decoded-size limit the cases run under (the files decode to a few KiB).
const LIMIT: u64 = 4 << 20;
/// A case's peak heap above what was allocated before it: the decoded-size limit, plus one
/// record's buffer at the record limit (a mutated length inside a compressed chunk is reserved
/// before the bytes are known to be there), plus 4 MiB for everything else.
const PEAK_BOUND: usize = LIMIT as usize + RECORD_LIMIT + (4 << 20);

fn layouts() -> Vec<Layout> {
    let mut out = Vec::new();
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        for (chunked, summary, json, metadata_last) in [
            (true, true, false, false),
            (true, false, true, false),
            (false, true, false, true),
            (false, false, true, false),
        ] {
            out.push(Layout {
                compression,
                chunked,
                summary,
                json,
                metadata_last,
            });
        }
    }
    out
}

/// Offsets of the top-level records (opcode byte) after the magic.
fn record_offsets(b: &[u8]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= b.len().saturating_sub(8) {
        out.push(pos);
        let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap_or([0; 8]));
        match usize::try_from(len).ok().and_then(|l| pos.checked_add(9 + l)) {
            Some(next) if next > pos => pos = next,
            _ => break,
        }
    }
    out
}

fn mutate(src: &[u8], records: &[usize], g: &mut warden::rng::Rng) -> Vec<u8> {
    let mut b = src.to_vec();
    let huge: [u64; 5] = [u64::MAX, 1 << 40, 1 << 31, u64::from(u32::MAX), 1 << 27];
    match g.random_range(0..6u32) {
        0 => {
            for _ in 0..g.random_range(1..=8u32) {
                let i = g.random_range(0..b.len());
                b[i] ^= 1 << g.random_range(0..8u32);
            }
        }
        1 => b.truncate(g.random_range(0..b.len())),
        2 => {
            // A record's length field.
            let r = records[g.random_range(0..records.len())];
            let v = huge[g.random_range(0..huge.len())];
            b[r + 1..r + 9].copy_from_slice(&v.to_le_bytes());
        }
        3 => {
            // A field inside a record's body (chunk sizes, string lengths, counts).
            let r = records[g.random_range(0..records.len())];
            let at = (r + 9 + g.random_range(0..48usize)).min(b.len().saturating_sub(8));
            let v = huge[g.random_range(0..huge.len())];
            let n = if g.random_bool(0.5) { 8 } else { 4 };
            b[at..at + n].copy_from_slice(&v.to_le_bytes()[..n]);
        }
        4 => {
            // Splice a slice of the file over another place.
            let len = g.random_range(1..=64usize).min(b.len() / 2);
            let from = g.random_range(0..b.len() - len);
            let to = g.random_range(0..b.len() - len);
            let piece = b[from..from + len].to_vec();
            b[to..to + len].copy_from_slice(&piece);
        }
        _ => {
            // Random bytes inserted in the middle.
            let at = g.random_range(8..b.len());
            let junk: Vec<u8> = (0..g.random_range(1..=32u32)).map(|_| g.random()).collect();
            b.splice(at..at, junk);
        }
    }
    b
}

#[test]
fn mutated_mcap_files_are_refused_cleanly() {
    // The message only: the default hook's backtrace (RUST_BACKTRACE=1 in CI) allocates tens of
    // MiB while symbolizing, which is the hook's memory, not the decoder's.
    std::panic::set_hook(Box::new(|info| eprintln!("{info}")));
    let d = declared(box_space(3), box_space(2));
    let ts = transitions(3, 8, 3, 2);
    let files: Vec<(Vec<u8>, Vec<usize>)> = layouts()
        .into_iter()
        .map(|l| {
            let b = mcap_bytes(&ts, &d, l);
            let r = record_offsets(&b);
            (b, r)
        })
        .collect();
    let limits = Limits {
        max_decoded_bytes: LIMIT,
        ..Limits::UNLIMITED
    };
    let mut g = warden::rng::rng(SEED);
    let (mut accepted, mut refused, mut worst, mut reader_panics) = (0u64, 0u64, 0usize, 0u64);
    let mut codes = std::collections::BTreeMap::<&str, u64>::new();
    for case in 0..CASES {
        let (src, records) = &files[(case as usize) % files.len()];
        let bytes = mutate(src, records, &mut g);
        let before = CURRENT.load(Ordering::Relaxed);
        PEAK.store(before, Ordering::Relaxed);
        let out = std::panic::catch_unwind(|| decode_within(&bytes[..], "/warden/transitions", &limits));
        let peak = PEAK.load(Ordering::Relaxed).saturating_sub(before);
        worst = worst.max(peak);
        let out = out.unwrap_or_else(|_| panic!("case {case} (seed {SEED:#x}): the decoder panicked"));
        assert!(
            peak < PEAK_BOUND,
            "case {case}: the decoder's heap peaked {peak} bytes above its start"
        );
        match out {
            Ok(_) => accepted += 1,
            Err(e) => {
                refused += 1;
                let api = ApiError::from(e);
                assert!(
                    !matches!(api.code, Code::Internal) && !api.message.is_empty(),
                    "case {case}: {:?} {}",
                    api.code,
                    api.message
                );
                *codes.entry(api.code.as_str()).or_default() += 1;
                if api.message.contains(READER_PANIC) {
                    reader_panics += 1;
                }
            }
        }
    }
    eprintln!(
        "{CASES} cases (seed {SEED:#x}): {refused} refused {codes:?} ({reader_panics} of them a panic inside the mcap reader, caught), {accepted} still valid; worst heap peak {} KiB",
        worst >> 10
    );
    assert!(refused > CASES / 2, "most mutations must be refused: {refused}");
}
