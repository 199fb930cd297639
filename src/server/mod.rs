//! Composition root: binds the REST and gRPC listeners, runs them, shuts down gracefully.

pub mod grpc;
mod grpc_records;
mod http;
pub mod rest;
mod tls;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tonic::transport::server::TcpIncoming;

use crate::pb;
use crate::service::Warden;

/// A running server: its bound addresses and the handle to stop it.
pub struct Running {
    pub rest_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub warden: Arc<Warden>,
    shutdown: CancellationToken,
    tasks: Vec<JoinHandle<Result<(), String>>>,
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr} ({what}): {source}")]
    Bind {
        addr: SocketAddr,
        what: &'static str,
        source: std::io::Error,
    },
    #[error("recovering the data directory: {0}")]
    Recover(#[from] crate::store::StoreError),
    #[error("gRPC reflection: {0}")]
    Reflection(String),
    #[error(
        "refusing to listen on {addr} ({what}) with auth.enabled = false: anyone who can reach it could act, train and delete; enable auth, bind a loopback address, or set auth.allow_insecure_remote = true"
    )]
    InsecureRemote { addr: SocketAddr, what: &'static str },
    #[error("TLS: {0}")]
    Tls(String),
}

/// Without auth, only loopback listeners (unless the operator says otherwise).
fn check_exposure(cfg: &crate::config::Config, rest: SocketAddr, grpc: SocketAddr) -> Result<(), ServeError> {
    if cfg.auth.enabled || cfg.auth.allow_insecure_remote {
        return Ok(());
    }
    for (addr, what) in [(rest, "REST"), (grpc, "gRPC")] {
        if !addr.ip().is_loopback() {
            return Err(ServeError::InsecureRemote { addr, what });
        }
    }
    Ok(())
}

/// Binds both listeners and starts serving. Returns once both accept connections.
pub async fn start(warden: Arc<Warden>, rest_addr: SocketAddr, grpc_addr: SocketAddr) -> Result<Running, ServeError> {
    check_exposure(&warden.config, rest_addr, grpc_addr)?;
    let tls = tls::load(&warden.config.server)?;
    // Install the metrics recorder before the first request is counted.
    crate::telemetry::prometheus();
    warden.recover().await?;
    if !warden.config.inference.startup_aliases.is_empty() {
        tokio::spawn(warden.clone().warm_startup_aliases());
    }
    let rest = TcpListener::bind(rest_addr).await.map_err(|source| ServeError::Bind {
        addr: rest_addr,
        what: "REST",
        source,
    })?;
    let grpc = TcpListener::bind(grpc_addr).await.map_err(|source| ServeError::Bind {
        addr: grpc_addr,
        what: "gRPC",
        source,
    })?;
    let rest_addr = rest.local_addr().map_err(|source| ServeError::Bind {
        addr: rest_addr,
        what: "REST",
        source,
    })?;
    let grpc_addr = grpc.local_addr().map_err(|source| ServeError::Bind {
        addr: grpc_addr,
        what: "gRPC",
        source,
    })?;
    let shutdown = CancellationToken::new();

    let app = rest::router(warden.clone());
    let stop = shutdown.clone();
    let server_cfg = warden.config.server.clone();
    let rest_tls = tls.as_ref().map(|t| t.rest.clone());
    let rest_task = tokio::spawn(async move {
        http::serve(rest, app, server_cfg, rest_tls, stop).await;
        Ok(())
    });

    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<pb::dataset_service_server::DatasetServiceServer<grpc::DatasetApi>>()
        .await;
    health
        .set_serving::<pb::job_service_server::JobServiceServer<grpc::JobApi>>()
        .await;
    health
        .set_serving::<pb::policy_service_server::PolicyServiceServer<grpc::PolicyApi>>()
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServeError::Reflection(e.to_string()))?;
    let datasets = pb::dataset_service_server::DatasetServiceServer::new(grpc::DatasetApi { warden: warden.clone() })
        .max_decoding_message_size(64 << 20);
    let jobs_warden = warden.clone();
    let policy_warden = warden.clone();
    // Without TCP_NODELAY a unary call waits ~40 ms on Nagle + delayed ACK.
    let incoming = TcpIncoming::from(grpc).with_nodelay(Some(true));
    let grpc_limits = warden.config.server.grpc.clone();
    let stop = shutdown.clone();
    let mut grpc_server = tonic::transport::Server::builder();
    if let Some(t) = &tls {
        grpc_server = grpc_server
            .tls_config(t.grpc.clone())
            .map_err(|e| ServeError::Tls(format!("gRPC: {e}")))?;
    }
    let grpc_task = tokio::spawn(async move {
        grpc_server
            .max_concurrent_streams(grpc_limits.max_concurrent_streams)
            .http2_keepalive_interval(Some(Duration::from_secs(grpc_limits.keepalive_secs)))
            .http2_keepalive_timeout(Some(Duration::from_secs(grpc_limits.keepalive_timeout_secs)))
            .timeout(Duration::from_secs(grpc_limits.request_timeout_secs))
            .add_service(health_service)
            .add_service(reflection)
            .add_service(datasets)
            .add_service(pb::job_service_server::JobServiceServer::new(grpc::JobApi {
                warden: jobs_warden,
            }))
            .add_service(pb::policy_service_server::PolicyServiceServer::new(grpc::PolicyApi {
                warden: policy_warden,
            }))
            .serve_with_incoming_shutdown(incoming, stop.cancelled_owned())
            .await
            .map_err(|e| e.to_string())
    });
    tracing::info!(rest = %rest_addr, grpc = %grpc_addr, tls = tls.is_some(), data_dir = %warden.config.storage.data_dir.display(), "warden serving");
    Ok(Running {
        rest_addr,
        grpc_addr,
        warden,
        shutdown,
        tasks: vec![rest_task, grpc_task],
    })
}

impl Running {
    /// Stops accepting connections and waits up to `grace` for in-flight requests.
    pub async fn shutdown(self, grace: Duration) {
        self.shutdown.cancel();
        let all = futures_util::future::join_all(self.tasks);
        match tokio::time::timeout(grace, all).await {
            Ok(results) => {
                for r in results.into_iter().flatten() {
                    if let Err(e) = r {
                        tracing::error!(error = %e, "server task ended with an error");
                    }
                }
                tracing::info!("shut down cleanly");
            }
            Err(_) => tracing::warn!(
                grace_secs = grace.as_secs(),
                "in-flight requests did not finish within the grace period"
            ),
        }
    }
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT received, shutting down"),
        _ = term => tracing::info!("SIGTERM received, shutting down"),
    }
}
