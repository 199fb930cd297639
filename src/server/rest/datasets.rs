//! `/v1/datasets`: streamed MCAP upload, list, get, delete.

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::TryStreamExt;
use serde::{Deserialize, Serialize};

use super::{ApiResult, AppState, Authorized, ListQuery, body_error, need, query};
use crate::error::{ApiError, Code, ErrorBody};
use crate::service::datasets::DatasetRecord;

#[derive(Deserialize, Default, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub(super) struct UploadQuery {
    /// The dataset's name (required).
    name: Option<String>,
}

/// An upload's answer: the record, and whether this upload stored it.
#[derive(Serialize, utoipa::ToSchema)]
pub struct UploadedDataset {
    #[serde(flatten)]
    pub record: DatasetRecord,
    /// False when the same transitions were stored before (the existing record is returned).
    pub created: bool,
}

/// A page of datasets.
#[derive(Serialize, utoipa::ToSchema)]
pub struct DatasetPage {
    pub datasets: Vec<DatasetRecord>,
    /// The next page's `cursor`; null on the last page.
    pub next_cursor: Option<String>,
}

#[utoipa::path(post, path = "/v1/datasets", tag = "datasets", security(("bearer" = ["write"])), params(UploadQuery),
    request_body(content = Vec<u8>, content_type = "application/octet-stream",
        description = "An MCAP file of transitions (docs/dataset-contract.md), streamed"),
    responses(
        (status = 201, description = "Stored", body = UploadedDataset),
        (status = 200, description = "The same transitions were stored before", body = UploadedDataset),
        (status = 400, description = "The file breaks the dataset contract: which record, which field, what was expected", body = ErrorBody),
        (status = 409, description = "Stored before with another cost threshold, reward range or env", body = ErrorBody),
        (status = 413, description = "Larger than `datasets.max_upload_bytes`", body = ErrorBody),
        (status = 415, description = "Not an MCAP file", body = ErrorBody),
        (status = 429, description = "`datasets.max_concurrent_uploads` uploads are running", body = ErrorBody),
    ))]
pub(super) async fn upload_dataset(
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
    Ok((status, Json(UploadedDataset { record, created })).into_response())
}

#[utoipa::path(get, path = "/v1/datasets", tag = "datasets", security(("bearer" = ["read"])), params(ListQuery),
    responses((status = 200, description = "Datasets, oldest first", body = DatasetPage),
        (status = 400, description = "A bad query string", body = ErrorBody)))]
pub(super) async fn list_datasets(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    RawQuery(raw): RawQuery,
) -> ApiResult<Json<DatasetPage>> {
    let q: ListQuery = query(raw)?;
    let (datasets, next_cursor) = s.list_datasets(q.limit, q.cursor.as_deref()).await?;
    Ok(Json(DatasetPage { datasets, next_cursor }))
}

#[utoipa::path(get, path = "/v1/datasets/{id}", tag = "datasets", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = "Dataset id (`ds_…`)")),
    responses((status = 200, description = "The dataset record", body = DatasetRecord),
        (status = 404, description = "No such dataset", body = ErrorBody)))]
pub(super) async fn get_dataset(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<DatasetRecord>> {
    Ok(Json(s.get_dataset(&id).await?))
}

#[utoipa::path(delete, path = "/v1/datasets/{id}", tag = "datasets", security(("bearer" = ["admin"])),
    params(("id" = String, Path, description = "Dataset id (`ds_…`)")),
    responses((status = 204, description = "Deleted"),
        (status = 404, description = "No such dataset", body = ErrorBody),
        (status = 409, description = "A queued or running job uses it", body = ErrorBody)))]
pub(super) async fn delete_dataset(
    State(s): State<AppState>,
    _: Authorized<need::Admin>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.delete_dataset(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}
