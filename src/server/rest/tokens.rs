//! `/v1/tokens` (admin): create, list, revoke.

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

use super::{ApiResult, AppState, Authorized, json_body, need};
use crate::auth::{Scope, Scopes};
use crate::error::{ApiError, ErrorBody};
use crate::service::tokens::{NewToken, TokenInfo};

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateToken {
    pub name: String,
    /// At least one; `admin` implies the others.
    pub scopes: Vec<Scope>,
}

/// Every token (never a secret).
#[derive(Serialize, utoipa::ToSchema)]
pub struct TokenList {
    pub tokens: Vec<TokenInfo>,
}

#[utoipa::path(post, path = "/v1/tokens", tag = "tokens", security(("bearer" = ["admin"])),
    request_body = CreateToken,
    responses((status = 201, description = "Created; the only answer that shows the secret", body = NewToken),
        (status = 400, description = "A bad body or no scope", body = ErrorBody)))]
pub(super) async fn create_token(
    State(s): State<AppState>,
    _: Authorized<need::Admin>,
    body: Body,
) -> ApiResult<Response> {
    let req: CreateToken = json_body(body).await?;
    if req.scopes.is_empty() {
        return Err(ApiError::invalid(
            "`scopes` must name at least one of read, write, infer, admin",
        ));
    }
    let token = s.create_token(&req.name, Scopes(req.scopes)).await?;
    Ok((StatusCode::CREATED, Json(token)).into_response())
}

#[utoipa::path(get, path = "/v1/tokens", tag = "tokens", security(("bearer" = ["admin"])),
    responses((status = 200, description = "Every token, revoked ones with `revoked_at`", body = TokenList)))]
pub(super) async fn list_tokens(State(s): State<AppState>, _: Authorized<need::Admin>) -> ApiResult<Json<TokenList>> {
    Ok(Json(TokenList {
        tokens: s.list_tokens().await?,
    }))
}

#[utoipa::path(delete, path = "/v1/tokens/{id}", tag = "tokens", security(("bearer" = ["admin"])),
    params(("id" = String, Path, description = "Token id (`tok_…`)")),
    responses((status = 204, description = "Revoked"),
        (status = 404, description = "No such token", body = ErrorBody)))]
pub(super) async fn revoke_token(
    State(s): State<AppState>,
    _: Authorized<need::Admin>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.revoke_token(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}
