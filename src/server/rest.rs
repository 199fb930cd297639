//! REST API (axum). Thin: authorize (the `Authorized` extractor), parse, call `Warden`, map errors.

use std::marker::PhantomData;
use std::sync::Arc;

use axum::Json;
use axum::body::Body;
use axum::extract::{FromRequestParts, MatchedPath, Path, RawQuery, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use futures_util::{StreamExt, TryStreamExt};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use tracing::Instrument;
use tracing_opentelemetry::OpenTelemetrySpanExt;

use crate::auth::{Scope, Scopes};
use crate::error::{ApiError, Code};
use crate::service::{Caller, Warden};
use crate::telemetry::{self, RequestTimer, trace_context};

type AppState = Arc<Warden>;
type ApiResult<T> = Result<T, ApiError>;

pub fn router(state: AppState) -> axum::Router {
    axum::Router::new()
        .route("/livez", get(livez))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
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

async fn livez() -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok"}))
}

async fn readyz(State(s): State<AppState>) -> Response {
    if let Err(e) = s.db.ping().await {
        return ApiError::new(Code::Unavailable, format!("database not reachable: {e}")).into_response();
    }
    let pending = s.startup_not_ready();
    if !pending.is_empty() {
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(serde_json::json!({"status": "not_ready", "pending_aliases": pending})),
        )
            .into_response();
    }
    Json(serde_json::json!({"status": "ready"})).into_response()
}

async fn metrics(State(s): State<AppState>, _: Authorized<need::Read>) -> ApiResult<Response> {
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

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct UploadQuery {
    name: Option<String>,
}

async fn upload_dataset(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    headers: HeaderMap,
    RawQuery(raw): RawQuery,
    body: Body,
) -> ApiResult<Response> {
    let q: UploadQuery = query(raw)?;
    let name = q
        .name
        .ok_or_else(|| ApiError::invalid("query parameter `name` is required: POST /v1/datasets?name=NAME"))?;
    let limit = s.config.datasets.max_upload_bytes;
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if let Some(len) = declared
        && len > limit
    {
        return Err(ApiError::new(
            Code::PayloadTooLarge,
            format!("upload of {len} bytes exceeds the limit of {limit} bytes (datasets.max_upload_bytes)"),
        ));
    }
    let stream = body.into_data_stream().map_err(|e| body_error(&e));
    let (record, created) = s.upload_dataset(&name, stream).await?;
    let status = if created { StatusCode::CREATED } else { StatusCode::OK };
    let mut v = serde_json::to_value(&record).map_err(|e| ApiError::internal(e.to_string()))?;
    if let Some(obj) = v.as_object_mut() {
        obj.insert("created".into(), created.into());
    }
    Ok((status, Json(v)).into_response())
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    limit: Option<u32>,
    cursor: Option<String>,
}

async fn list_datasets(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    RawQuery(raw): RawQuery,
) -> ApiResult<Json<serde_json::Value>> {
    let q: ListQuery = query(raw)?;
    let (datasets, next) = s.list_datasets(q.limit, q.cursor.as_deref()).await?;
    Ok(Json(serde_json::json!({"datasets": datasets, "next_cursor": next})))
}

async fn get_dataset(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    Ok(Json(s.get_dataset(&id).await?).into_response())
}

async fn delete_dataset(
    State(s): State<AppState>,
    _: Authorized<need::Admin>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.delete_dataset(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateToken {
    name: String,
    scopes: Vec<Scope>,
}

async fn create_token(State(s): State<AppState>, _: Authorized<need::Admin>, body: Body) -> ApiResult<Response> {
    let req: CreateToken = json_body(body).await?;
    if req.scopes.is_empty() {
        return Err(ApiError::invalid(
            "`scopes` must name at least one of read, write, infer, admin",
        ));
    }
    let token = s.create_token(&req.name, Scopes(req.scopes)).await?;
    Ok((StatusCode::CREATED, Json(token)).into_response())
}

async fn list_tokens(State(s): State<AppState>, _: Authorized<need::Admin>) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(serde_json::json!({"tokens": s.list_tokens().await?})))
}

async fn revoke_token(
    State(s): State<AppState>,
    _: Authorized<need::Admin>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.revoke_token(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

async fn submit_job(State(s): State<AppState>, _: Authorized<need::Write>, body: Body) -> ApiResult<Response> {
    let sub: crate::service::jobs::JobSubmission = json_body(body).await?;
    let (job, created) = s.submit_job(sub).await?;
    let status = if created { StatusCode::CREATED } else { StatusCode::OK };
    Ok((status, Json(job)).into_response())
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct JobListQuery {
    state: Option<String>,
    algorithm: Option<String>,
    limit: Option<u32>,
    cursor: Option<String>,
}

async fn list_jobs(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    RawQuery(raw): RawQuery,
) -> ApiResult<Json<serde_json::Value>> {
    let q: JobListQuery = query(raw)?;
    let (jobs, next) = s.list_jobs(q.state, q.algorithm, q.limit, q.cursor).await?;
    Ok(Json(serde_json::json!({"jobs": jobs, "next_cursor": next})))
}

async fn get_job(State(s): State<AppState>, _: Authorized<need::Read>, Path(id): Path<String>) -> ApiResult<Response> {
    Ok(Json(s.get_job(&id).await?).into_response())
}

async fn cancel_job(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    Ok(Json(s.cancel_job(&id).await?).into_response())
}

async fn job_metrics(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(
        serde_json::json!({"job": id, "metrics": s.job_metrics(&id).await?}),
    ))
}

async fn job_checkpoints(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(
        serde_json::json!({"job": id, "checkpoints": s.job_checkpoints(&id).await?}),
    ))
}

/// An evaluation job's rollouts as MCAP (`write_mcap: true`).
async fn job_rollouts(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    s.get_job(&id).await?;
    let path = s.blobs.rollouts_path(&id);
    let bytes = tokio::fs::read(&path).await.map_err(|_| {
        ApiError::not_found(format!(
            "job `{id}` has no rollouts (eval jobs with `write_mcap: true` write them)"
        ))
    })?;
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/octet-stream"),
            ),
            (
                header::CONTENT_DISPOSITION,
                HeaderValue::from_static("attachment; filename=\"rollouts.mcap\""),
            ),
        ],
        bytes,
    )
        .into_response())
}

async fn list_policies(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    RawQuery(raw): RawQuery,
) -> ApiResult<Json<serde_json::Value>> {
    let q: ListQuery = query(raw)?;
    let (policies, next) = s.list_policies(q.limit, q.cursor).await?;
    Ok(Json(serde_json::json!({"policies": policies, "next_cursor": next})))
}

async fn get_policy(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(s.get_policy(&id).await?))
}

/// Server-Sent Events: every stored event of the job (state changes, progress, checkpoints)
/// from the beginning (or after `Last-Event-ID`), then new ones, then `end` with the final
/// record once the job is final.
async fn job_events(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    use crate::service::jobs::WatchItem;
    use axum::response::sse::{Event, KeepAlive, Sse};
    s.get_job(&id).await?;
    let after: i64 = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let header = auth_header(&headers).map(str::to_string);
    let stream = s.while_authorized(header, Scope::Read, Box::pin(s.watch_job(id, after)?));
    let stream = stream.map(|item| {
        Ok::<_, std::convert::Infallible>(match item {
            Ok(WatchItem::Event(e)) => Event::default().id(e.id.to_string()).event(e.kind).data(e.data),
            Ok(WatchItem::End(j)) => Event::default()
                .event("end")
                .data(serde_json::to_string(&j).unwrap_or_default()),
            Err(e) => Event::default().event("error").data(e.message),
        })
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActBody {
    observation: Vec<f32>,
    seed: Option<u64>,
    candidates: Option<u32>,
    gate: Option<String>,
    #[serde(default)]
    return_candidates: bool,
}

/// The JSON form of a served action (absent values are null, never zero).
pub fn served_json(s: &crate::service::policies::Served) -> serde_json::Value {
    let o = &s.output;
    let mut v = serde_json::json!({
        "action": o.action,
        "branch": o.branch.map_or("NONE", |b| b.as_str()),
        "v_h_low": o.v_h_low, "v_h_up": o.v_h_up, "q_h": o.q_h,
        "policy": s.policy, "latency_us": s.latency_us, "seed": o.seed,
    });
    if let Some(c) = &o.candidates {
        v["candidates"] = c
            .iter()
            .map(|(a, q)| serde_json::json!({"action": a, "q_h": q}))
            .collect();
    }
    v
}

async fn act(
    State(s): State<AppState>,
    _: Authorized<need::Infer>,
    Path(id): Path<String>,
    body: Body,
) -> ApiResult<Json<serde_json::Value>> {
    let b: ActBody = json_body(body).await?;
    let opts = crate::service::policies::ActRequestOptions {
        seed: b.seed,
        candidates: b.candidates,
        gate: b.gate,
        return_candidates: b.return_candidates,
    };
    let served = s.act(&id, b.observation, &opts).await?;
    tracing::info!(policy = %served.policy, branch = ?served.output.branch, latency_us = served.latency_us, "act");
    Ok(Json(served_json(&served)))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AliasBody {
    policy: String,
}

async fn put_alias(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    Path(name): Path<String>,
    body: Body,
) -> ApiResult<Json<serde_json::Value>> {
    let b: AliasBody = json_body(body).await?;
    Ok(Json(s.move_alias(&name, &b.policy).await?))
}

async fn rollback_alias(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    Path(name): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(s.rollback_alias(&name).await?))
}

async fn get_alias(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(name): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(s.alias_info(&name).await?))
}

async fn list_aliases(State(s): State<AppState>, _: Authorized<need::Read>) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(s.list_aliases().await?))
}
