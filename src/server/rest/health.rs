//! Liveness, readiness and the Prometheus metrics.

use std::collections::BTreeMap;

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use super::{ApiResult, AppState, Authorized, need};
use crate::error::{ApiError, Code, ErrorBody};
use crate::telemetry;

/// `/livez` and `/readyz`.
#[derive(Serialize, utoipa::ToSchema)]
pub struct Health {
    /// `ok` (live), `ready` or `not_ready`.
    pub status: &'static str,
    /// Startup aliases not yet loaded and warm, with why (`not_ready` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pending_aliases: Option<BTreeMap<String, String>>,
}

#[utoipa::path(get, path = "/livez", tag = "health",
    responses((status = 200, description = "The process runs", body = Health)))]
pub(super) async fn livez() -> Json<Health> {
    Json(Health {
        status: "ok",
        pending_aliases: None,
    })
}

#[utoipa::path(get, path = "/readyz", tag = "health",
    responses(
        (status = 200, description = "The database answers and the startup aliases are warm", body = Health),
        (status = 503, description = "Startup aliases still loading (a `Health` body) or the database unreachable (an error body)", body = ErrorBody),
    ))]
pub(super) async fn readyz(State(s): State<AppState>) -> Response {
    if let Err(e) = s.db.ping().await {
        return ApiError::new(Code::Unavailable, format!("database not reachable: {e}")).into_response();
    }
    let pending = s.startup_not_ready();
    if !pending.is_empty() {
        let body = Health {
            status: "not_ready",
            pending_aliases: Some(pending),
        };
        return (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response();
    }
    Json(Health {
        status: "ready",
        pending_aliases: None,
    })
    .into_response()
}

#[utoipa::path(get, path = "/metrics", tag = "health", security(("bearer" = ["read"])),
    responses(
        (status = 200, description = "Prometheus text exposition (docs/operations.md, \"Metrics\")", body = String, content_type = "text/plain"),
    ))]
pub(super) async fn metrics(State(s): State<AppState>, _: Authorized<need::Read>) -> ApiResult<Response> {
    // Queue gauges are read from the database, so they are right whichever process runs the jobs.
    if let Ok(counts) = s.db.job_counts().await {
        for state in crate::service::jobs::STATES {
            let n = counts.iter().find(|(st, _)| st == state).map_or(0, |c| c.1);
            metrics::gauge!("warden_jobs", "state" => state).set(n as f64);
        }
        let queued = counts.iter().find(|(st, _)| st == "queued").map_or(0, |c| c.1);
        metrics::gauge!("warden_queue_depth").set(queued as f64);
    }
    let body = telemetry::prometheus().render();
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], body).into_response())
}
