//! The REST listener's connection loop (hyper, not `axum::serve`, for the transport limits):
//! at most `server.max_connections` connections; a client that does not finish its request
//! headers within `server.header_read_timeout_secs`, or leaves a request body idle for
//! `server.request_idle_timeout_secs`, is cut off; with TLS the handshake shares the header
//! timeout; graceful shutdown lets requests in flight finish.

use std::sync::Arc;
use std::time::Duration;

use hyper::server::conn::http1::Builder;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::{GracefulShutdown, Watcher};
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio_rustls::TlsAcceptor;
use tokio_util::sync::CancellationToken;
use tower_http::timeout::RequestBodyTimeout;

use crate::config::ServerConfig;

/// The REST app as hyper serves it.
type Service = TowerToHyperService<RequestBodyTimeout<axum::Router>>;

/// Serves `app` on `listener` until `stop`, then waits for open requests to finish.
pub async fn serve(
    listener: TcpListener,
    app: axum::Router,
    cfg: ServerConfig,
    tls: Option<TlsAcceptor>,
    stop: CancellationToken,
) {
    let slots = Arc::new(tokio::sync::Semaphore::new(cfg.max_connections.max(1)));
    let app = RequestBodyTimeout::new(app, Duration::from_secs(cfg.request_idle_timeout_secs));
    let header_timeout = Duration::from_secs(cfg.header_read_timeout_secs);
    let mut builder = Builder::new();
    builder.timer(TokioTimer::new()).header_read_timeout(header_timeout);
    let graceful = GracefulShutdown::new();
    loop {
        // Past the limit, connections wait in the listen backlog until one closes.
        let permit = tokio::select! {
            p = slots.clone().acquire_owned() => match p {
                Ok(p) => p,
                Err(_) => break,
            },
            () = stop.cancelled() => break,
        };
        let stream = tokio::select! {
            r = listener.accept() => match r {
                Ok((s, _)) => s,
                Err(e) => {
                    // EMFILE and the like: back off briefly instead of spinning.
                    tracing::warn!(error = %e, "accepting a REST connection failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = stop.cancelled() => break,
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(app.clone());
        let (builder, watcher, tls) = (builder.clone(), graceful.watcher(), tls.clone());
        tokio::spawn(async move {
            match tls {
                None => serve_io(&builder, watcher, stream, service).await,
                // The handshake is part of the request head: the same timeout bounds it.
                Some(acceptor) => match tokio::time::timeout(header_timeout, acceptor.accept(stream)).await {
                    Ok(Ok(tls_stream)) => serve_io(&builder, watcher, tls_stream, service).await,
                    Ok(Err(e)) => tracing::debug!(error = %e, "TLS handshake failed"),
                    Err(_) => tracing::debug!("TLS handshake timed out"),
                },
            }
            drop(permit);
        });
    }
    graceful.shutdown().await;
}

/// Serves one connection (plain or TLS) until it closes or the graceful shutdown ends it.
async fn serve_io<I>(builder: &Builder, watcher: Watcher, io: I, service: Service)
where
    I: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    if let Err(e) = watcher.watch(builder.serve_connection(TokioIo::new(io), service)).await {
        tracing::debug!(error = %e, "REST connection closed with an error");
    }
}
