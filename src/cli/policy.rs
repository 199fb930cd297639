//! `warden policy`: import and export artifacts in the local data directory.

use std::path::PathBuf;

use anyhow::Result;

use warden::config::Config;

use super::{open_warden, print_json};

#[derive(clap::Subcommand)]
pub enum PolicyCmd {
    /// Register an artifact directory (from `warden train --out` or an export).
    Import { dir: PathBuf },
    /// Write a registered policy (id or alias) to a new directory.
    Export { id: String, dir: PathBuf },
}

pub async fn run(cmd: PolicyCmd, cfg: Config) -> Result<()> {
    let warden = open_warden(cfg).await?;
    let m = match cmd {
        PolicyCmd::Import { dir } => warden.import_policy(&dir).await?,
        PolicyCmd::Export { id, dir } => warden.export_policy(&id, &dir).await?,
    };
    print_json(&serde_json::to_value(&m)?)
}
