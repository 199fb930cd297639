//! A policy artifact is a self-describing directory: `manifest.json` plus the weight files it
//! lists with their sha256. It can be served and evaluated without the job that made it, and
//! copied between installations; `warden train --out DIR` writes the same layout.

use std::fs;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::dataset::Space;

pub const FORMAT: &str = "warden.policy.v1";
pub const MANIFEST: &str = "manifest.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub name: String,
    pub sha256: String,
    pub size_bytes: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub id: String,
    pub algorithm: String,
    /// The config the policy was trained with (every default filled in).
    pub config: Value,
    pub seed: u64,
    pub job_id: Option<String>,
    pub dataset_id: Option<String>,
    pub dataset_content_hash: String,
    pub observation_space: Space,
    pub action_space: Space,
    /// Observation normalization applied before the network (mean / std per dimension).
    pub normalization: Value,
    /// Algorithm-specific serving parameters (network shape, encodings, gate settings).
    pub serving: Value,
    /// The algorithm's result summary at the end of training.
    pub result: Value,
    pub compute_backend: String,
    pub warden_version: String,
    pub created_at: String,
    pub files: Vec<FileEntry>,
}

#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("policy artifact {path}: {problem}")]
    Invalid { path: String, problem: String },
    #[error("policy artifact i/o: {0}")]
    Io(#[from] std::io::Error),
}

fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// Writes `files` and the manifest (with their hashes filled in) into `dir`, which must not
/// exist yet: everything is staged in a sibling temp directory and renamed into place.
pub fn write_dir(dir: &Path, mut manifest: Manifest, files: &[(String, Vec<u8>)]) -> Result<Manifest, ArtifactError> {
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(parent)?;
    if dir.exists() {
        return Err(ArtifactError::Invalid {
            path: dir.display().to_string(),
            problem: "already exists".into(),
        });
    }
    let stage = tempfile::Builder::new().prefix(".warden-policy-").tempdir_in(parent)?;
    manifest.files.clear();
    for (name, bytes) in files {
        if name.contains('/') || name == MANIFEST {
            return Err(ArtifactError::Invalid {
                path: name.clone(),
                problem: "bad file name".into(),
            });
        }
        write_synced(&stage.path().join(name), bytes)?;
        manifest.files.push(FileEntry {
            name: name.clone(),
            sha256: hex::encode(Sha256::digest(bytes)),
            size_bytes: bytes.len() as u64,
        });
    }
    let json = serde_json::to_vec_pretty(&manifest).map_err(std::io::Error::other)?;
    write_synced(&stage.path().join(MANIFEST), &json)?;
    fs::File::open(stage.path())?.sync_all()?;
    let staged = stage.keep();
    if let Err(e) = fs::rename(&staged, dir) {
        let _ = fs::remove_dir_all(&staged);
        return Err(e.into());
    }
    fs::File::open(parent)?.sync_all()?;
    Ok(manifest)
}

/// Reads an artifact and verifies every listed file's size and sha256.
pub fn read_dir(dir: &Path) -> Result<(Manifest, crate::algo::NamedBlobs), ArtifactError> {
    let invalid = |problem: String| ArtifactError::Invalid {
        path: dir.display().to_string(),
        problem,
    };
    let m: Manifest =
        serde_json::from_slice(&fs::read(dir.join(MANIFEST))?).map_err(|e| invalid(format!("{MANIFEST}: {e}")))?;
    if m.format != FORMAT {
        return Err(invalid(format!("format `{}` is not `{FORMAT}`", m.format)));
    }
    let mut files = Vec::new();
    for f in &m.files {
        let bytes = fs::read(dir.join(&f.name))?;
        if bytes.len() as u64 != f.size_bytes || hex::encode(Sha256::digest(&bytes)) != f.sha256 {
            return Err(invalid(format!(
                "`{}` does not match its sha256 in the manifest",
                f.name
            )));
        }
        files.push((f.name.clone(), bytes));
    }
    Ok((m, files))
}
