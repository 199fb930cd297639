//! `/v1/jobs`: submit, list, get, cancel, and a job's events, metrics, checkpoints and rollouts.

use std::collections::BTreeMap;

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};

use super::{ApiResult, AppState, Authorized, auth_header, json_body, need, query};
use crate::auth::Scope;
use crate::error::{ApiError, ErrorBody};
use crate::service::jobs::{CheckpointInfo, JobRecord, JobSubmission, MetricPoint};

#[derive(Deserialize, Default, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub(super) struct JobListQuery {
    /// Only jobs in this state: queued, running, succeeded, failed, cancelled.
    state: Option<String>,
    /// Only jobs of this algorithm.
    algorithm: Option<String>,
    /// Items per page (default `datasets.default_page_size`, at most `datasets.max_page_size`).
    limit: Option<u32>,
    /// The previous page's `next_cursor`.
    cursor: Option<String>,
}

/// A page of jobs, oldest first.
#[derive(Serialize, utoipa::ToSchema)]
pub struct JobPage {
    pub jobs: Vec<JobRecord>,
    /// The next page's `cursor`; null on the last page.
    pub next_cursor: Option<String>,
}

/// A job's stored metric series, by name.
#[derive(Serialize, utoipa::ToSchema)]
pub struct JobMetrics {
    pub job: String,
    pub metrics: BTreeMap<String, Vec<MetricPoint>>,
}

/// A job's stored checkpoints.
#[derive(Serialize, utoipa::ToSchema)]
pub struct JobCheckpoints {
    pub job: String,
    pub checkpoints: Vec<CheckpointInfo>,
}

const JOB_ID: &str = "Job id (`job_…`)";

#[utoipa::path(post, path = "/v1/jobs", tag = "jobs", security(("bearer" = ["write"])),
    request_body = JobSubmission,
    responses((status = 201, description = "Queued", body = JobRecord),
        (status = 200, description = "A job with this `idempotency_key` exists: that job", body = JobRecord),
        (status = 400, description = "Unknown algorithm, a bad config key or value, or a job too large for `jobs.max_job_memory_bytes`", body = ErrorBody),
        (status = 404, description = "No such dataset", body = ErrorBody)))]
pub(super) async fn submit_job(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    body: Body,
) -> ApiResult<Response> {
    let sub: JobSubmission = json_body(body).await?;
    let (job, created) = s.submit_job(sub).await?;
    let status = if created { StatusCode::CREATED } else { StatusCode::OK };
    Ok((status, Json(job)).into_response())
}

#[utoipa::path(get, path = "/v1/jobs", tag = "jobs", security(("bearer" = ["read"])), params(JobListQuery),
    responses((status = 200, description = "Jobs, oldest first", body = JobPage),
        (status = 400, description = "A bad query string or state", body = ErrorBody)))]
pub(super) async fn list_jobs(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    RawQuery(raw): RawQuery,
) -> ApiResult<Json<JobPage>> {
    let q: JobListQuery = query(raw)?;
    let (jobs, next_cursor) = s.list_jobs(q.state, q.algorithm, q.limit, q.cursor).await?;
    Ok(Json(JobPage { jobs, next_cursor }))
}

#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = JOB_ID)),
    responses((status = 200, description = "The job", body = JobRecord),
        (status = 404, description = "No such job", body = ErrorBody)))]
pub(super) async fn get_job(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<JobRecord>> {
    Ok(Json(s.get_job(&id).await?))
}

#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", tag = "jobs", security(("bearer" = ["write"])),
    params(("id" = String, Path, description = JOB_ID)),
    responses((status = 200, description = "Cancelled (queued) or asked to stop at its next step (running)", body = JobRecord),
        (status = 404, description = "No such job", body = ErrorBody),
        (status = 409, description = "The job is already final", body = ErrorBody)))]
pub(super) async fn cancel_job(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    Path(id): Path<String>,
) -> ApiResult<Json<JobRecord>> {
    Ok(Json(s.cancel_job(&id).await?))
}

#[utoipa::path(get, path = "/v1/jobs/{id}/metrics", tag = "jobs", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = JOB_ID)),
    responses((status = 200, description = "Every stored metric series", body = JobMetrics),
        (status = 404, description = "No such job", body = ErrorBody)))]
pub(super) async fn job_metrics(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<JobMetrics>> {
    let metrics = s.job_metrics(&id).await?;
    Ok(Json(JobMetrics { job: id, metrics }))
}

#[utoipa::path(get, path = "/v1/jobs/{id}/checkpoints", tag = "jobs", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = JOB_ID)),
    responses((status = 200, description = "The kept checkpoints", body = JobCheckpoints),
        (status = 404, description = "No such job", body = ErrorBody)))]
pub(super) async fn job_checkpoints(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<JobCheckpoints>> {
    let checkpoints = s.job_checkpoints(&id).await?;
    Ok(Json(JobCheckpoints { job: id, checkpoints }))
}

/// An evaluation job's rollouts as MCAP (`write_mcap: true`).
#[utoipa::path(get, path = "/v1/jobs/{id}/rollouts", tag = "jobs", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = JOB_ID)),
    responses((status = 200, description = "The rollouts as MCAP", body = Vec<u8>, content_type = "application/octet-stream"),
        (status = 404, description = "No such job, or it wrote no rollouts", body = ErrorBody)))]
pub(super) async fn job_rollouts(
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

/// Server-Sent Events: every stored event of the job (state changes, progress, checkpoints)
/// from the beginning (or after `Last-Event-ID`), then new ones, then `end` with the final
/// record once the job is final.
#[utoipa::path(get, path = "/v1/jobs/{id}/events", tag = "jobs", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = JOB_ID),
        ("Last-Event-ID" = Option<i64>, Header, description = "Resume after this event id")),
    responses((status = 200, description = "Server-Sent Events: `state`, `progress`, `checkpoint`, … (data: JSON), then `end` (data: the final JobRecord)", body = String, content_type = "text/event-stream"),
        (status = 404, description = "No such job", body = ErrorBody),
        (status = 429, description = "`server.max_watchers` watchers are open", body = ErrorBody)))]
pub(super) async fn job_events(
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
