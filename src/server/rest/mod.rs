//! REST API (axum). Thin: authorize (the `Authorized` extractor), parse, call `Warden`, map errors.
//! One module per resource; every handler carries its OpenAPI description (`openapi`).

mod datasets;
mod health;
mod jobs;
pub mod openapi;
mod policies;
mod tokens;

use std::marker::PhantomData;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::{FromRequestParts, MatchedPath, Request};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, header};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::routing::{delete, get, post};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use tracing::Instrument;
use tracing_opentelemetry::OpenTelemetrySpanExt;

use crate::error::{ApiError, Code};
use crate::service::{Caller, Warden};
use crate::telemetry::{RequestTimer, trace_context};

type AppState = Arc<Warden>;
type ApiResult<T> = Result<T, ApiError>;

use datasets::*;
use health::*;
use jobs::*;
use policies::*;
use tokens::*;

pub fn router(state: AppState) -> axum::Router {
    axum::Router::new()
        .route("/livez", get(livez))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi::document))
        .route("/v1/datasets", get(list_datasets).post(upload_dataset))
        .route("/v1/datasets/{id}", get(get_dataset).delete(delete_dataset))
        .route("/v1/jobs", get(list_jobs).post(submit_job))
        .route("/v1/jobs/{id}", get(get_job))
        .route("/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/v1/jobs/{id}/events", get(job_events))
        .route("/v1/jobs/{id}/metrics", get(job_metrics))
        .route("/v1/jobs/{id}/checkpoints", get(job_checkpoints))
        .route("/v1/jobs/{id}/rollouts", get(job_rollouts))
        .route("/v1/policies", get(list_policies))
        .route("/v1/policies/{id}", get(get_policy))
        .route("/v1/policies/{id}/act", post(act))
        .route("/v1/aliases", get(list_aliases))
        .route("/v1/aliases/{name}", get(get_alias).put(put_alias))
        .route("/v1/aliases/{name}/rollback", post(rollback_alias))
        .route("/v1/tokens", get(list_tokens).post(create_token))
        .route("/v1/tokens/{id}", delete(revoke_token))
        .fallback(not_found)
        .layer(middleware::from_fn(observe))
        .with_state(state)
}

/// One span, one request id, one latency sample and one count per request.
async fn observe(req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let request_id = req
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128)
        .map(str::to_string)
        .unwrap_or_else(|| uuid::Uuid::now_v7().to_string());
    let method = req.method().as_str().to_string();
    let span = tracing::info_span!(
        "http",
        request_id = %request_id,
        method = %method,
        route = %route,
        status = tracing::field::Empty,
        otel.name = %format!("{method} {route}"),
        otel.kind = "server",
        otel.status_code = tracing::field::Empty,
        trace_id = tracing::field::Empty,
        span_id = tracing::field::Empty,
    );
    trace_context::adopt(&span, trace_context::remote(req.headers()));
    trace_context::record_ids(&span);
    span.set_attribute("http.request.method", method.clone());
    span.set_attribute("http.route", route.clone());
    let mut timer = RequestTimer::start("http", method, route);
    let mut resp = next.run(req).instrument(span.clone()).await;
    let status = resp.status();
    timer.status(status.as_u16().to_string());
    span.record("status", status.as_u16());
    span.set_attribute("http.response.status_code", i64::from(status.as_u16()));
    if status.is_server_error() {
        span.record("otel.status_code", "error");
    }
    span.in_scope(|| tracing::info!(status = status.as_u16(), "request done"));
    if let Ok(v) = HeaderValue::from_str(&request_id) {
        resp.headers_mut().insert("x-request-id", v);
    }
    trace_context::inject(&span, resp.headers_mut());
    resp
}

fn auth_header(headers: &HeaderMap) -> Option<&str> {
    headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok())
}

/// A request whose token holds the scope `S` (`need::Read`, …). As a handler's first
/// extractor after the state it runs before anything else of the request is read, so a
/// caller without a valid token cannot make the server parse a query or buffer a body.
pub struct Authorized<S>(pub Caller, PhantomData<S>);

/// The scopes a handler can require, as types (`Authorized<need::Write>`).
pub mod need {
    use crate::auth::Scope;

    pub trait Required {
        const SCOPE: Scope;
    }
    macro_rules! scopes {
        ($($name:ident),*) => {$(
            pub struct $name;
            impl Required for $name {
                const SCOPE: Scope = Scope::$name;
            }
        )*};
    }
    scopes!(Read, Write, Infer, Admin);
}

impl<S: need::Required> FromRequestParts<AppState> for Authorized<S> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> ApiResult<Self> {
        let caller = state.authorize(auth_header(&parts.headers), S::SCOPE).await?;
        Ok(Self(caller, PhantomData))
    }
}

/// `limit` and `cursor` of a paged list.
#[derive(Deserialize, Default, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ListQuery {
    /// Items per page (default `datasets.default_page_size`, at most `datasets.max_page_size`).
    limit: Option<u32>,
    /// The previous page's `next_cursor`.
    cursor: Option<String>,
}

fn query<T: DeserializeOwned + Default>(raw: Option<String>) -> ApiResult<T> {
    match raw {
        None => Ok(T::default()),
        Some(q) => serde_urlencoded::from_str(&q).map_err(|e| ApiError::invalid(format!("query string: {e}"))),
    }
}

/// Largest JSON request body (job submissions, act calls, aliases, tokens).
const JSON_BODY_LIMIT: usize = 2 << 20;

/// Reads and parses a JSON body. Handlers call it after their `Authorized` extractor, so a
/// client without a valid token cannot make the server buffer a body.
async fn json_body<T: DeserializeOwned>(body: Body) -> ApiResult<T> {
    let bytes = axum::body::to_bytes(body, JSON_BODY_LIMIT)
        .await
        .map_err(|e| body_error(&e))?;
    serde_json::from_slice(&bytes).map_err(|e| ApiError::invalid(format!("request body: {e}")))
}

/// Whether `E` is anywhere in the error's source chain.
fn caused_by<E: std::error::Error + 'static>(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut at = Some(e);
    while let Some(err) = at {
        if err.is::<E>() {
            return true;
        }
        at = err.source();
    }
    false
}

/// What a client receives when its request body could not be read.
fn body_error(e: &axum::Error) -> ApiError {
    if caused_by::<http_body_util::LengthLimitError>(e) {
        ApiError::new(
            Code::PayloadTooLarge,
            format!("request body exceeds {JSON_BODY_LIMIT} bytes"),
        )
    } else if caused_by::<tower_http::timeout::TimeoutError>(e) {
        ApiError::invalid("request body: the client sent nothing for too long (server.request_idle_timeout_secs)")
    } else {
        ApiError::invalid(format!("reading the request body: {e}"))
    }
}

async fn not_found() -> ApiError {
    ApiError::not_found("no such route")
}
