//! Policy artifacts written by an earlier release still load and act as they did then: one
//! committed artifact per algorithm and serving form under `tests/fixtures/artifacts/` (made by
//! `tests/fixtures/artifacts/make.sh`), each beside the actions it served when it was made
//! (`served.json`: observation, seed, action, branch), on both compute backends. A serving
//! block or loader change that an old artifact no longer satisfies, or that changes what it
//! serves, fails here.
//! With `WARDEN_BLESS=1` a fixture without a `served.json` gets one (how `make.sh` records new
//! fixtures); an existing record is never rewritten.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use warden::algo::backend::ComputeBackend;
use warden::dataset::Space;
use warden::policy::runtime::{ActOptions, LoadedPolicy};

#[derive(Debug, Serialize, Deserialize)]
struct Served {
    cases: Vec<Case>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Case {
    obs: Vec<f32>,
    seed: u64,
    action: Vec<f32>,
    branch: Option<String>,
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/artifacts")
}

/// Observation `k` of a space: spread over [−1, 1] per dimension (clamped to the bounds), or
/// state `k mod n`.
fn observation(space: &Space, k: usize) -> Vec<f32> {
    match space {
        Space::Discrete { n } => vec![(k as u64 % (*n).max(1)) as f32],
        Space::Box { low, high } => (0..low.len())
            .map(|i| {
                let v = ((i * 7 + k * 3) % 11) as f64 / 5.0 - 1.0;
                v.clamp(low[i], high[i]) as f32
            })
            .collect(),
    }
}

fn serve(policy: &LoadedPolicy) -> Vec<Case> {
    (0..6)
        .map(|k| {
            let obs = observation(&policy.manifest.observation_space, k);
            let seed = 1000 + k as u64;
            let out = policy.act(
                &obs,
                &ActOptions {
                    seed,
                    ..ActOptions::default()
                },
            );
            Case {
                obs,
                seed,
                action: out.action,
                branch: out.branch.map(|b| b.as_str().to_string()),
            }
        })
        .collect()
}

#[test]
fn every_committed_artifact_loads_and_serves_what_it_served() {
    let bless = std::env::var_os("WARDEN_BLESS").is_some();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(fixtures())
        .expect("tests/fixtures/artifacts")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("manifest.json").is_file())
        .collect();
    dirs.sort();
    let algorithms: Vec<String> = dirs
        .iter()
        .map(|d| {
            let dir = d.display();
            // Both compute backends load it and serve what it served (recorded on the first).
            let runs: Vec<(String, Vec<Case>)> = [ComputeBackend::Flex, ComputeBackend::Ndarray]
                .iter()
                .map(|backend| {
                    let policy = LoadedPolicy::load_dir(d, &backend.device())
                        .unwrap_or_else(|e| panic!("{dir} no longer loads on {}: {e}", backend.as_str()));
                    (policy.manifest.algorithm.clone(), serve(&policy))
                })
                .collect();
            let file = d.join("served.json");
            if bless && !file.exists() {
                let text = serde_json::to_string_pretty(&Served {
                    cases: runs[0].1.clone(),
                })
                .expect("json");
                std::fs::write(&file, text + "\n").expect("write served.json");
            }
            let text = std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{dir}/served.json: {e}"));
            let then: Served = serde_json::from_str(&text).expect("served.json");
            for (_, now) in &runs {
                assert_eq!(then.cases.len(), now.len(), "{dir}");
                for (t, n) in then.cases.iter().zip(now) {
                    assert_eq!((&t.obs, t.seed), (&n.obs, n.seed), "{dir}: the cases changed");
                    assert_eq!(t.branch, n.branch, "{dir}: branch at {:?}", t.obs);
                    // Diffusion policies go through GEMM kernels that differ by CPU and backend:
                    // close, not bitwise.
                    let close = t.action.len() == n.action.len()
                        && t.action.iter().zip(&n.action).all(|(a, b)| (a - b).abs() <= 1e-3);
                    assert!(
                        close,
                        "{dir}: at {:?} served {:?}, then {:?}",
                        t.obs, n.action, t.action
                    );
                }
            }
            runs[0].0.clone()
        })
        .collect();
    for a in ["bc-all", "bc-safe", "bplc", "copo", "episode-bc", "fisor", "sdqc"] {
        assert!(
            algorithms.iter().any(|x| x == a),
            "no committed `{a}` artifact: {algorithms:?}"
        );
    }
}
