//! `warden policy import` (and every artifact load) refuses manifests whose id or file names
//! would leave the artifact directory, symlinks, and files whose size the manifest does not
//! give — before reading them — and writes nothing outside `<data_dir>/policies/`.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use warden::algo::ComputeBackend;
use warden::env::behavior::BehaviorSpec;
use warden::env::generate::{GenerateSpec, generate_dataset};
use warden::error::Code;

use crate::common::*;

/// A real artifact to tamper with (bc-safe, a few steps).
fn artifact(root: &Path) -> PathBuf {
    let spec = GenerateSpec {
        env: "hazard-nav".into(),
        params: Default::default(),
        behavior: BehaviorSpec::Mixed,
        episodes: 3,
        seed: 2,
        layout: Default::default(),
    };
    let d = generate_dataset(&spec).expect("generate");
    let out = root.join("good");
    let config = json!({"preset": "tiny", "steps": 10});
    warden::jobs::local::train_to_dir_quiet("bc-safe", &config, 1, ComputeBackend::Flex, &d, &out).expect("train");
    out
}

/// A copy of `good` under `root/name` with its manifest changed by `edit`.
fn tampered(root: &Path, good: &Path, name: &str, edit: impl FnOnce(&mut Value, &Path)) -> PathBuf {
    let dir = root.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    for e in std::fs::read_dir(good).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.join(e.file_name())).unwrap();
    }
    let path = dir.join("manifest.json");
    let mut m: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut m, &dir);
    std::fs::write(&path, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    dir
}

/// Every path under `dir`, sorted.
fn tree(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                stack.push(p.clone());
            }
            out.push(p);
        }
    }
    out.sort();
    out
}

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imports_that_would_escape_the_data_directory_are_refused() {
    let server = TestServer::start().await;
    let scratch = tempfile::tempdir().unwrap();
    let root = scratch.path();
    let good = artifact(root);
    let weights = {
        let m: Value = serde_json::from_slice(&std::fs::read(good.join("manifest.json")).unwrap()).unwrap();
        m["files"][0]["name"].as_str().unwrap().to_string()
    };
    let outside = std::fs::read(good.join(&weights)).unwrap();
    let host = std::fs::read("/etc/hostname").unwrap_or_default();

    let cases: Vec<(&str, PathBuf, &str)> = vec![
        (
            "id with a path",
            tampered(root, &good, "id", |m, _| m["id"] = json!("pol_/../../escaped")),
            "is not a policy id",
        ),
        (
            "file name with ..",
            tampered(root, &good, "dotdot", |m, dir| {
                // The named file exists (one level up) with the right hash.
                std::fs::write(dir.parent().unwrap().join("x"), &outside).unwrap();
                m["files"][0]["name"] = json!("../x");
            }),
            "is not a plain name",
        ),
        (
            "absolute file name",
            tampered(root, &good, "absolute", |m, _| {
                m["files"][0]["name"] = json!("/etc/hostname");
                m["files"][0]["sha256"] = json!(sha256_hex(&host));
                m["files"][0]["size_bytes"] = json!(host.len());
            }),
            "is not a plain name",
        ),
        (
            "symlink",
            tampered(root, &good, "symlink", |_, dir| {
                let real = dir.parent().unwrap().join("real-weights");
                std::fs::write(&real, &outside).unwrap();
                std::fs::remove_file(dir.join(&weights)).unwrap();
                std::os::unix::fs::symlink(&real, dir.join(&weights)).unwrap();
            }),
            "symbolic link",
        ),
        (
            "size the manifest does not give",
            tampered(root, &good, "size", |m, _| {
                let n = m["files"][0]["size_bytes"].as_u64().unwrap();
                m["files"][0]["size_bytes"] = json!(n - 1);
            }),
            "bytes; expected",
        ),
    ];
    let data_dir = server.dir.path().to_path_buf();
    let before = tree(&data_dir);
    for (what, dir, reason) in cases {
        let err = server
            .warden()
            .import_policy(&dir)
            .await
            .expect_err(&format!("{what}: must be refused"));
        assert_eq!(err.code, Code::InvalidArgument, "{what}: {err}");
        assert!(err.message.contains(reason), "{what}: `{reason}` in {err}");
        assert_eq!(tree(&data_dir), before, "{what}: nothing written in the data directory");
        assert!(!data_dir.join("escaped").exists(), "{what}");
    }
    // The untampered artifact imports, and only under policies/.
    let m = server
        .warden()
        .import_policy(&good)
        .await
        .expect("a good artifact imports");
    let added: Vec<PathBuf> = tree(&data_dir).into_iter().filter(|p| !before.contains(p)).collect();
    let home = data_dir.join("policies").join(&m.id);
    assert!(
        !added.is_empty() && added.iter().all(|p| p.starts_with(&home)),
        "{added:?}"
    );
}
