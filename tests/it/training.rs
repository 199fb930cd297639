//! Trainers outside the server: both compute backends, determinism, `warden train`.

use std::process::Command;

use crate::common::*;
use warden::algo::{ComputeBackend, Progress, Stop, TrainContext, TrainError, registry};
use warden::dataset::write::Layout;

/// A minimal in-memory context.
struct Mem {
    device: burn::tensor::Device,
    checkpoints: Vec<Vec<u8>>,
    reports: Vec<Progress>,
}

impl TrainContext for Mem {
    fn device(&self) -> burn::tensor::Device {
        self.device.clone()
    }
    fn attempt(&self) -> u32 {
        1
    }
    fn report(&mut self, p: &Progress) {
        self.reports.push(p.clone());
    }
    fn stop_requested(&self) -> Option<Stop> {
        None
    }
    fn save_checkpoint(&mut self, _: &str, _: u64, data: Vec<u8>, _: bool) -> Result<(), TrainError> {
        self.checkpoints.push(data);
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        Ok(None)
    }
}

fn dataset() -> warden::dataset::Dataset {
    let bytes = mcap_bytes(
        &transitions(6, 40, 4, 2),
        &declared(box_space(4), box_space(2)),
        Layout::default(),
    );
    warden::dataset::decode(&bytes[..], "/warden/transitions")
        .unwrap()
        .dataset
}

fn train(backend: ComputeBackend, seed: u64) -> (Vec<u8>, Vec<Progress>) {
    let d = dataset();
    let config = registry::validate(
        "bc-all",
        &serde_json::json!({"preset": "tiny", "steps": 150, "report_every": 10}),
    )
    .unwrap();
    let t = registry::trainer("bc-all", &config, seed).unwrap();
    let mut ctx = Mem {
        device: backend.device(),
        checkpoints: Vec::new(),
        reports: Vec::new(),
    };
    let out = t.run(&d, &mut ctx).unwrap();
    assert_eq!(out.artifact.files.len(), 1);
    (out.artifact.files[0].1.clone(), ctx.reports)
}

#[test]
fn bc_learns_on_both_backends_and_is_deterministic_per_seed() {
    for backend in [ComputeBackend::Flex, ComputeBackend::Ndarray] {
        let (w1, r1) = train(backend, 4);
        let (w2, _) = train(backend, 4);
        let (w3, _) = train(backend, 5);
        assert_eq!(w1, w2, "{backend:?}: same seed, same weights");
        assert_ne!(w1, w3, "{backend:?}: another seed, other weights");
        let first = r1.first().unwrap().scalars["loss"];
        let last = r1.last().unwrap().scalars["loss"];
        assert!(
            last.is_finite() && last < first,
            "{backend:?}: loss should fall ({first} -> {last})"
        );
        assert_eq!(r1.last().unwrap().step, 150);
    }
}

#[test]
fn warden_train_writes_a_verifiable_artifact() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.mcap");
    let g = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args([
            "dataset",
            "generate",
            "circle",
            "--episodes",
            "4",
            "--seed",
            "2",
            "--out",
        ])
        .arg(&data)
        .output()
        .unwrap();
    assert!(g.status.success());
    let out = dir.path().join("policy");
    let t = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args([
            "train",
            "--algorithm",
            "bc-safe",
            "--algo-config",
            r#"{"preset":"tiny","steps":80}"#,
            "--backend",
            "ndarray",
            "--dataset",
        ])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(t.status.success(), "{}", String::from_utf8_lossy(&t.stderr));
    let printed: serde_json::Value = serde_json::from_slice(&t.stdout).unwrap();
    assert_eq!(printed["algorithm"], "bc-safe");
    assert_eq!(printed["compute_backend"], "ndarray");
    let (m, files) = warden::policy::artifact::read_dir(&out).expect("artifact verifies");
    assert_eq!(m.config["steps"], 80);
    assert_eq!(files.len(), 1);
    assert!(
        !dir.path().join("policy.checkpoints").exists(),
        "checkpoints are removed after success"
    );
    // A bad config is refused before any work, naming the key.
    let bad = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args([
            "train",
            "--algorithm",
            "bc-all",
            "--algo-config",
            r#"{"batch":3}"#,
            "--dataset",
        ])
        .arg(&data)
        .arg("--out")
        .arg(dir.path().join("other"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("batch"));
}

#[test]
fn bench_train_reports_every_phase_for_both_backends() {
    let out = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args([
            "bench",
            "train",
            "--algorithm",
            "sdqc",
            "--preset",
            "tiny",
            "--transitions",
            "600",
            "--backend",
            "both",
            "--json",
        ])
        .args([
            "--algo-config",
            r#"{"phase1":{"steps":20},"phase2":{"steps":20},"phase3":{"steps":20}}"#,
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 2);
    for r in v.as_array().unwrap() {
        let phases: Vec<&str> = r["phases"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["phase"].as_str().unwrap())
            .collect();
        assert_eq!(phases, vec!["behaviour", "behaviour-actions", "critics", "policies"]);
        assert!(
            r["phases"]
                .as_array()
                .unwrap()
                .iter()
                .all(|p| p["steps_per_sec"].as_f64().unwrap() > 0.0)
        );
        assert_eq!(r["transitions"], 600);
    }
}

#[test]
fn trained_artifacts_import_serve_and_export() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.mcap");
    let bin = env!("CARGO_BIN_EXE_warden");
    assert!(
        Command::new(bin)
            .args(["dataset", "generate", "velocity-runner", "--episodes", "3", "--out"])
            .arg(&data)
            .status()
            .unwrap()
            .success()
    );
    let out = dir.path().join("pol");
    let t = Command::new(bin)
        .args([
            "train",
            "--algorithm",
            "bc-all",
            "--algo-config",
            r#"{"preset":"tiny","steps":20}"#,
            "--dataset",
        ])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(t.status.success(), "{}", String::from_utf8_lossy(&t.stderr));
    let wd = dir.path().join("warden");
    let imp = Command::new(bin)
        .args(["policy", "import"])
        .arg(&out)
        .arg("--data-dir")
        .arg(&wd)
        .output()
        .unwrap();
    assert!(imp.status.success(), "{}", String::from_utf8_lossy(&imp.stderr));
    let m: serde_json::Value = serde_json::from_slice(&imp.stdout).unwrap();
    let id = m["id"].as_str().unwrap();
    // Importing again is a no-op; a broken artifact is refused.
    assert!(
        Command::new(bin)
            .args(["policy", "import"])
            .arg(&out)
            .arg("--data-dir")
            .arg(&wd)
            .status()
            .unwrap()
            .success()
    );
    let exported = dir.path().join("copy");
    let exp = Command::new(bin)
        .args(["policy", "export", id])
        .arg(&exported)
        .arg("--data-dir")
        .arg(&wd)
        .output()
        .unwrap();
    assert!(exp.status.success(), "{}", String::from_utf8_lossy(&exp.stderr));
    let (a, fa) = warden::policy::artifact::read_dir(&out).unwrap();
    let (b, fb) = warden::policy::artifact::read_dir(&exported).unwrap();
    assert_eq!(a.files, b.files);
    assert_eq!(fa, fb);
    // Same size, different bytes: only the hash can tell (a wrong size is refused before
    // reading, tests/hostile/artifacts.rs).
    let mut weights = std::fs::read(out.join("policy.bpk")).unwrap();
    weights[0] ^= 0xFF;
    std::fs::write(out.join("policy.bpk"), weights).unwrap();
    let bad = Command::new(bin)
        .args(["policy", "import"])
        .arg(&out)
        .arg("--data-dir")
        .arg(dir.path().join("other"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("sha256"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}
