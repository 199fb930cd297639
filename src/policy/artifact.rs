//! A policy artifact is a self-describing directory: `manifest.json` plus the weight files it
//! lists with their sha256. It can be served and evaluated without the job that made it, and
//! copied between installations; `warden train --out DIR` writes the same layout.

use std::fs;
use std::io::{Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::dataset::Space;

pub const FORMAT: &str = "warden.policy.v1";
pub const MANIFEST: &str = "manifest.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct FileEntry {
    pub name: String,
    pub sha256: String,
    pub size_bytes: u64,
}

/// A policy artifact's `manifest.json` (docs/jobs.md, "Policy artifacts").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Manifest {
    pub format: String,
    pub id: String,
    pub algorithm: String,
    /// The config the policy was trained with (every default filled in).
    #[schema(value_type = Object)]
    pub config: Value,
    pub seed: u64,
    pub job_id: Option<String>,
    pub dataset_id: Option<String>,
    pub dataset_content_hash: String,
    pub observation_space: Space,
    pub action_space: Space,
    /// Observation normalization applied before the network (mean / std per dimension).
    #[schema(value_type = Object)]
    pub normalization: Value,
    /// Algorithm-specific serving parameters (network shape, encodings, gate settings).
    #[schema(value_type = Object)]
    pub serving: Value,
    /// The algorithm's result summary at the end of training.
    #[schema(value_type = Object)]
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

/// Largest manifest read: it holds configs and result summaries, never weights.
const MAX_MANIFEST_BYTES: u64 = 64 << 20;

/// A policy id as Warden makes them: `pol_` (or `ckpt_`, a checkpoint served as a policy) and
/// 32 lowercase hex digits. Anything else could name a path outside the policies directory.
pub fn check_id(id: &str) -> Result<(), String> {
    let hex = id
        .strip_prefix("pol_")
        .or_else(|| id.strip_prefix("ckpt_"))
        .unwrap_or("");
    if hex.len() == 32 && hex.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)) {
        Ok(())
    } else {
        Err(format!(
            "manifest id `{id}` is not a policy id (`pol_` and 32 lowercase hex digits)"
        ))
    }
}

/// A weight file's name: a plain name in the artifact directory, never a path.
pub fn check_file_name(name: &str) -> Result<(), String> {
    let plain = !name.is_empty()
        && name != "."
        && name != ".."
        && name != MANIFEST
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if plain {
        Ok(())
    } else {
        Err(format!(
            "file name `{name}` is not a plain name (letters, digits, `.`, `_`, `-`; not `.`, `..` or `{MANIFEST}`)"
        ))
    }
}

/// Reads `path` if it is a regular file (not a symlink) of at most `max` bytes, checking the
/// size before reading; `exact` also requires that size.
fn read_regular(path: &Path, max: u64, exact: bool) -> Result<Vec<u8>, String> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let meta = fs::symlink_metadata(path).map_err(|e| format!("`{name}`: {e}"))?;
    if meta.file_type().is_symlink() {
        return Err(format!(
            "`{name}` is a symbolic link; artifacts hold regular files only"
        ));
    }
    if !meta.is_file() {
        return Err(format!("`{name}` is not a regular file"));
    }
    let size_ok = if exact { meta.len() == max } else { meta.len() <= max };
    if !size_ok {
        let want = if exact { "" } else { "at most " };
        return Err(format!("`{name}` has {} bytes; expected {want}{max}", meta.len()));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    // `take` bounds the read even if the file grew since the check.
    fs::File::open(path)
        .and_then(|f| f.take(max + 1).read_to_end(&mut bytes))
        .map_err(|e| format!("`{name}`: {e}"))?;
    if bytes.len() as u64 != meta.len() {
        return Err(format!("`{name}` changed while it was read"));
    }
    Ok(bytes)
}

/// Every check a manifest's own fields must pass before any path is built from them.
fn check_manifest(m: &Manifest) -> Result<(), String> {
    if m.format != FORMAT {
        return Err(format!("format `{}` is not `{FORMAT}`", m.format));
    }
    check_id(&m.id)?;
    let mut seen = std::collections::HashSet::new();
    for f in &m.files {
        check_file_name(&f.name)?;
        if !seen.insert(f.name.as_str()) {
            return Err(format!("file `{}` is listed twice", f.name));
        }
    }
    Ok(())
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
        check_file_name(name).map_err(|problem| ArtifactError::Invalid {
            path: dir.display().to_string(),
            problem,
        })?;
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

/// Reads an artifact and verifies every listed file's size and sha256. The manifest's id and
/// file names are checked before they are used as paths; symlinks and other non-regular files
/// are refused, and each file's size is checked against the manifest before it is read.
pub fn read_dir(dir: &Path) -> Result<(Manifest, crate::algo::NamedBlobs), ArtifactError> {
    let invalid = |problem: String| ArtifactError::Invalid {
        path: dir.display().to_string(),
        problem,
    };
    let raw = read_regular(&dir.join(MANIFEST), MAX_MANIFEST_BYTES, false).map_err(invalid)?;
    let m: Manifest = serde_json::from_slice(&raw).map_err(|e| invalid(format!("{MANIFEST}: {e}")))?;
    check_manifest(&m).map_err(invalid)?;
    let mut files = Vec::new();
    for f in &m.files {
        let bytes = read_regular(&dir.join(&f.name), f.size_bytes, true).map_err(invalid)?;
        if hex::encode(Sha256::digest(&bytes)) != f.sha256 {
            return Err(invalid(format!(
                "`{}` does not match its sha256 in the manifest",
                f.name
            )));
        }
        files.push((f.name.clone(), bytes));
    }
    Ok((m, files))
}
