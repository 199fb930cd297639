//! The data directory: uploaded files and their columnar copies. Every write goes to a temp
//! path under `tmp/` first and is moved into place with a rename, so a crash or a rejected
//! upload never leaves a half-written dataset behind.
//!
//! Layout: `<data_dir>/datasets/<id>/original.mcap`, `<data_dir>/datasets/<id>/columns.safetensors`,
//! `<data_dir>/tmp/` (scratch, emptied at start).

use std::collections::HashSet;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use tempfile::{NamedTempFile, TempPath};

use super::StoreError;

#[derive(Debug, Clone)]
pub struct Blobs {
    root: PathBuf,
}

pub const ORIGINAL_FILE: &str = "original.mcap";
pub const COLUMNS_FILE: &str = "columns.safetensors";

impl Blobs {
    /// Opens the data directory, creating it and its subdirectories.
    pub fn open(root: &Path) -> Result<Self, StoreError> {
        for sub in ["datasets", "tmp", "jobs", "policies"] {
            fs::create_dir_all(root.join(sub))?;
        }
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    /// Empties `tmp/` (uploads a crash interrupted). Only the serving process may call this:
    /// another process's in-flight upload lives there.
    pub fn clear_scratch(&self) -> Result<usize, StoreError> {
        let mut n = 0;
        for entry in fs::read_dir(self.tmp_dir())? {
            let p = entry?.path();
            if p.is_dir() {
                fs::remove_dir_all(&p)?
            } else {
                fs::remove_file(&p)?
            }
            n += 1;
        }
        Ok(n)
    }

    fn tmp_dir(&self) -> PathBuf {
        self.root.join("tmp")
    }

    pub fn dataset_dir(&self, id: &str) -> PathBuf {
        self.root.join("datasets").join(id)
    }

    pub fn columns_path(&self, id: &str) -> PathBuf {
        self.dataset_dir(id).join(COLUMNS_FILE)
    }

    pub fn original_path(&self, id: &str) -> PathBuf {
        self.dataset_dir(id).join(ORIGINAL_FILE)
    }

    /// Where a job's checkpoints live.
    pub fn checkpoint_dir(&self, job_id: &str) -> PathBuf {
        self.root.join("jobs").join(job_id).join("checkpoints")
    }

    /// An evaluation job's rollouts (MCAP).
    pub fn rollouts_path(&self, job_id: &str) -> PathBuf {
        self.root.join("jobs").join(job_id).join("rollouts.mcap")
    }

    /// Where a policy artifact lives.
    pub fn policy_dir(&self, policy_id: &str) -> PathBuf {
        self.root.join("policies").join(policy_id)
    }

    /// Removes an artifact that was written but never registered (its job's end was refused).
    pub fn remove_policy_dir(&self, policy_id: &str) {
        if let Err(e) = fs::remove_dir_all(self.policy_dir(policy_id))
            && e.kind() != std::io::ErrorKind::NotFound
        {
            tracing::warn!(policy_id, error = %e, "could not remove an unregistered policy artifact");
        }
    }

    /// Writes a checkpoint atomically (temp file, fsync, rename, fsync of the directory) and
    /// returns its path and sha256. Blocking.
    pub fn write_checkpoint(&self, job_id: &str, step: u64, bytes: &[u8]) -> Result<(PathBuf, String), StoreError> {
        use sha2::Digest;
        let dir = self.checkpoint_dir(job_id);
        fs::create_dir_all(&dir)?;
        let name = format!("{step:012}-{}.ckpt", uuid::Uuid::now_v7().simple());
        let mut tmp = tempfile::Builder::new().prefix(".ckpt-").tempfile_in(&dir)?;
        tmp.write_all(bytes)?;
        tmp.as_file().sync_all()?;
        let path = dir.join(name);
        tmp.persist(&path).map_err(|e| e.error)?;
        fs::File::open(&dir)?.sync_all()?;
        Ok((path, hex::encode(sha2::Sha256::digest(bytes))))
    }

    /// Reads a checkpoint and checks it against its recorded sha256.
    pub fn read_checkpoint(&self, path: &Path, sha256: &str) -> Result<Vec<u8>, String> {
        use sha2::Digest;
        let bytes = fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let got = hex::encode(sha2::Sha256::digest(&bytes));
        if got != sha256 {
            return Err(format!(
                "{}: sha256 {got} does not match the recorded {sha256}",
                path.display()
            ));
        }
        Ok(bytes)
    }

    pub fn remove_file(&self, path: &Path) {
        let _ = fs::remove_file(path);
    }

    /// A scratch file for an incoming upload; deleted when dropped unless committed.
    pub fn upload_file(&self) -> Result<NamedTempFile, StoreError> {
        Ok(tempfile::Builder::new()
            .prefix("upload-")
            .suffix(".mcap")
            .tempfile_in(self.tmp_dir())?)
    }

    /// Moves an upload and its columnar copy into `datasets/<id>/` as one rename of a staged
    /// directory. Blocking: call from a blocking thread.
    /// `write_columns` writes (and syncs) the columnar file at the path it is given.
    pub fn commit_dataset(
        &self,
        id: &str,
        original: TempPath,
        write_columns: impl FnOnce(&Path) -> Result<(), crate::dataset::columnar::ColumnarError>,
    ) -> Result<(), StoreError> {
        let stage = tempfile::Builder::new().prefix("stage-").tempdir_in(self.tmp_dir())?;
        write_columns(&stage.path().join(COLUMNS_FILE))?;
        original
            .persist(stage.path().join(ORIGINAL_FILE))
            .map_err(|e| e.error)?;
        fs::File::open(stage.path())?.sync_all()?;
        let staged = stage.keep();
        if let Err(e) = fs::rename(&staged, self.dataset_dir(id)) {
            let _ = fs::remove_dir_all(&staged);
            return Err(e.into());
        }
        fs::File::open(self.root.join("datasets"))?.sync_all()?;
        Ok(())
    }

    pub fn remove_dataset(&self, id: &str) -> Result<(), StoreError> {
        match fs::remove_dir_all(self.dataset_dir(id)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e.into()),
            _ => Ok(()),
        }
    }

    /// Removes dataset directories the database does not know (left by a crash between the
    /// rename and the row insert). Returns how many were removed.
    pub fn sweep_orphans(&self, known: &HashSet<String>) -> Result<usize, StoreError> {
        let mut removed = 0;
        for entry in fs::read_dir(self.root.join("datasets"))? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().to_string();
            if !known.contains(&name) {
                fs::remove_dir_all(entry.path())?;
                removed += 1;
            }
        }
        Ok(removed)
    }
}
