//! `warden serve` and `warden worker`.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Result;

use warden::config::Config;

use super::open_warden;

#[derive(clap::Args)]
pub struct ServeArgs {
    /// REST listen address (overrides `server.rest_addr`); port 0 picks a free port.
    #[arg(long, value_name = "HOST:PORT")]
    rest_addr: Option<SocketAddr>,
    /// gRPC listen address (overrides `server.grpc_addr`); port 0 picks a free port.
    #[arg(long, value_name = "HOST:PORT")]
    grpc_addr: Option<SocketAddr>,
}

#[derive(clap::Args)]
pub struct WorkerArgs {
    /// Worker tasks in this process [default: jobs.workers, at least 1].
    #[arg(long)]
    workers: Option<u32>,
}

pub async fn serve(mut cfg: Config, args: ServeArgs) -> Result<()> {
    if let Some(a) = args.rest_addr {
        cfg.server.rest_addr = a;
    }
    if let Some(a) = args.grpc_addr {
        cfg.server.grpc_addr = a;
    }
    let (rest, grpc, grace) = (
        cfg.server.rest_addr,
        cfg.server.grpc_addr,
        cfg.server.shutdown_grace_secs,
    );
    let warden = open_warden(cfg).await?;
    if let Some(t) = warden.bootstrap_admin_token().await? {
        let path = warden.config.storage.data_dir.join("admin.token");
        eprintln!(
            "\nCreated the first admin token (shown once; also written to {}):\n\n    {}\n",
            path.display(),
            t.secret
        );
    }
    if !warden.config.auth.enabled {
        tracing::warn!("authentication is disabled (auth.enabled = false): every caller has every scope");
    }
    let running = warden::server::start(warden.clone(), rest, grpc).await?;
    let stop_workers = tokio_util::sync::CancellationToken::new();
    let workers = warden::jobs::spawn_workers(warden.clone(), warden.config.jobs.workers, stop_workers.clone());
    warden::server::shutdown_signal().await;
    // Stop claiming, checkpoint and release running jobs, then stop the servers.
    stop_workers.cancel();
    let _ = tokio::time::timeout(Duration::from_secs(grace), futures_util::future::join_all(workers)).await;
    running.shutdown(Duration::from_secs(grace)).await;
    Ok(())
}

pub async fn worker(cfg: Config, args: WorkerArgs) -> Result<()> {
    let grace = cfg.server.shutdown_grace_secs;
    let n = args.workers.unwrap_or(cfg.jobs.workers).max(1);
    let warden = open_warden(cfg).await?;
    let stop = tokio_util::sync::CancellationToken::new();
    let handles = warden::jobs::spawn_workers(warden, n, stop.clone());
    tracing::info!(workers = n, "warden worker running");
    warden::server::shutdown_signal().await;
    stop.cancel();
    let _ = tokio::time::timeout(Duration::from_secs(grace), futures_util::future::join_all(handles)).await;
    Ok(())
}
