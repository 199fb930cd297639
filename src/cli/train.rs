//! `warden train`: a policy from a local MCAP file, without a server.

use std::path::PathBuf;

use anyhow::Result;

use warden::config::Config;
use warden::service::datasets::inspect_file;

use super::{json_arg, print_json, training_algorithms};

#[derive(clap::Args)]
pub struct TrainArgs {
    /// The algorithm to train.
    #[arg(long, value_parser = training_algorithms())]
    algorithm: String,
    /// The dataset (MCAP file following the dataset contract).
    #[arg(long)]
    dataset: PathBuf,
    /// Output directory for the policy artifact (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// Config JSON, e.g. '{"preset":"tiny","steps":500}', or @FILE.
    #[arg(long = "algo-config", value_name = "JSON", default_value = "{}")]
    algo_config: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Compute backend [default: compute.backend].
    #[arg(long, value_enum)]
    backend: Option<warden::algo::ComputeBackend>,
}

pub async fn run(mut cfg: Config, args: TrainArgs) -> Result<()> {
    if let Some(b) = args.backend {
        cfg.compute.backend = b;
    }
    let config = json_arg(&args.algo_config)?;
    let echoed =
        warden::algo::registry::validate(&args.algorithm, &config).map_err(|e| anyhow::anyhow!("config: {e}"))?;
    if args.out.exists() {
        anyhow::bail!("{} exists; choose a new --out directory", args.out.display());
    }
    let topic = cfg.datasets.transitions_topic.clone();
    let limits = cfg.datasets.decode_limits();
    let path = args.dataset.clone();
    let decoded = tokio::task::spawn_blocking(move || inspect_file(&path, &topic, &limits)).await??;
    let backend = cfg.compute.backend;
    let (algorithm, seed, out) = (args.algorithm, args.seed, args.out);
    let manifest = tokio::task::spawn_blocking(move || {
        warden::jobs::local::train_to_dir(&algorithm, &echoed, seed, backend, &decoded.dataset, &out)
    })
    .await??;
    print_json(&serde_json::to_value(&manifest)?)
}
