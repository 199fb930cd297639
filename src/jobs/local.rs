//! `warden train`: one trainer run in this process, with a progress bar, checkpoints in
//! `<out>.checkpoints/` (a rerun with the same `--out` resumes from them) and the policy
//! artifact written to `<out>` in the same layout jobs produce.

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use sha2::Digest;

use crate::algo::{ComputeBackend, Progress, Stop, TrainContext, TrainError, registry};
use crate::dataset::Dataset;
use crate::policy::artifact::{self, Manifest};
use crate::store::new_id;

struct LocalContext {
    device: burn::tensor::Device,
    dir: PathBuf,
    bar: ProgressBar,
    phase: String,
}

impl TrainContext for LocalContext {
    fn device(&self) -> burn::tensor::Device {
        self.device.clone()
    }

    fn attempt(&self) -> u32 {
        1
    }

    fn report(&mut self, p: &Progress) {
        if p.phase != self.phase {
            self.phase = p.phase.clone();
            self.bar.set_prefix(p.phase.clone());
            self.bar.set_length(p.total);
        }
        self.bar.set_position(p.step);
        let s: Vec<String> = p.scalars.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
        self.bar.set_message(s.join("  "));
    }

    fn stop_requested(&self) -> Option<Stop> {
        None
    }

    fn save_checkpoint(&mut self, _phase: &str, step: u64, data: Vec<u8>, _is_final: bool) -> Result<(), TrainError> {
        let io = |e: std::io::Error| TrainError::Checkpoint(e.to_string());
        std::fs::create_dir_all(&self.dir).map_err(io)?;
        let mut tmp = tempfile::NamedTempFile::new_in(&self.dir).map_err(io)?;
        std::io::Write::write_all(&mut tmp, &data).map_err(io)?;
        tmp.as_file().sync_all().map_err(io)?;
        let sha = hex::encode(sha2::Sha256::digest(&data));
        tmp.persist(self.dir.join(format!("{step:012}-{sha}.ckpt")))
            .map_err(|e| io(e.error))?;
        Ok(())
    }

    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return Ok(None);
        };
        let mut names: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "ckpt"))
            .collect();
        names.sort();
        for p in names.iter().rev() {
            let Ok(bytes) = std::fs::read(p) else { continue };
            let want = p
                .file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.split('-').nth(1))
                .unwrap_or("");
            if hex::encode(sha2::Sha256::digest(&bytes)) == want {
                self.bar.println(format!("resuming from {}", p.display()));
                return Ok(Some(bytes));
            }
            self.bar.println(format!("skipping corrupt checkpoint {}", p.display()));
        }
        Ok(None)
    }
}

/// Trains `algorithm` on `dataset` and writes the artifact to `out`, drawing a progress bar
/// on stderr (when it is a terminal). Blocking.
pub fn train_to_dir(
    algorithm: &str,
    config: &serde_json::Value,
    seed: u64,
    backend: ComputeBackend,
    dataset: &Dataset,
    out: &Path,
) -> anyhow::Result<Manifest> {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>8} [{bar:40}] {pos}/{len} {per_sec} eta {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    train_with_bar(algorithm, config, seed, backend, dataset, out, bar)
}

/// [`train_to_dir`] without a bar of its own: for callers that draw their own progress
/// (reports, benchmarks), so two bars do not fight over the terminal.
pub fn train_to_dir_quiet(
    algorithm: &str,
    config: &serde_json::Value,
    seed: u64,
    backend: ComputeBackend,
    dataset: &Dataset,
    out: &Path,
) -> anyhow::Result<Manifest> {
    train_with_bar(algorithm, config, seed, backend, dataset, out, ProgressBar::hidden())
}

fn train_with_bar(
    algorithm: &str,
    config: &serde_json::Value,
    seed: u64,
    backend: ComputeBackend,
    dataset: &Dataset,
    out: &Path,
    bar: ProgressBar,
) -> anyhow::Result<Manifest> {
    let trainer = registry::trainer(algorithm, config, seed).map_err(|e| anyhow::anyhow!("config: {e}"))?;
    let dir = PathBuf::from(format!("{}.checkpoints", out.display()));
    let mut ctx = LocalContext {
        device: backend.device(),
        dir: dir.clone(),
        bar: bar.clone(),
        phase: String::new(),
    };
    let outcome = trainer.run(dataset, &mut ctx)?;
    bar.finish_and_clear();
    let id = new_id("pol_");
    let manifest = super::manifest_for(
        &id,
        algorithm,
        config.clone(),
        seed,
        None,
        None,
        dataset.content_hash(),
        (dataset.observation_space.clone(), dataset.action_space.clone()),
        &outcome,
        backend,
    );
    let m = artifact::write_dir(out, manifest, &outcome.artifact.files)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(m)
}
