//! `/v1/policies` (list, get, act) and `/v1/aliases` (list, get, move, roll back).

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, RawQuery, State};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::{ApiResult, AppState, Authorized, ListQuery, json_body, need, query};
use crate::algo::sdqc::gate::Branch;
use crate::error::ErrorBody;
use crate::policy::artifact::Manifest;
use crate::service::policies::{ActRequestOptions, AliasInfo, AliasList, AliasMoved, Served};

/// A page of policies (their manifests as stored).
#[derive(Serialize, utoipa::ToSchema)]
pub struct PolicyPage {
    #[schema(value_type = Vec<Manifest>)]
    pub policies: Vec<Value>,
    /// The next page's `cursor`; null on the last page.
    pub next_cursor: Option<String>,
}

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ActBody {
    /// One observation, as many numbers as the policy's observation space.
    pub observation: Vec<f32>,
    /// Seed of the policy's sampling (default: drawn by the server and returned).
    pub seed: Option<u64>,
    /// SDQC: candidates drawn per decision (default: the policy's own).
    pub candidates: Option<u32>,
    /// SDQC: the policies the gate may use: `all` (default), `reward+cost`, `tradeoff+cost`,
    /// `reward`, `tradeoff` or `cost` (an ablation).
    pub gate: Option<String>,
    /// SDQC: also return every candidate with its Q_h.
    #[serde(default)]
    pub return_candidates: bool,
}

/// The SDQC branch that acted; `NONE` for policies without a gate.
#[derive(Serialize, utoipa::ToSchema)]
#[serde(rename_all = "UPPERCASE")]
pub enum ServedBranch {
    Reward,
    Tradeoff,
    Cost,
    None,
}

impl From<Option<Branch>> for ServedBranch {
    fn from(b: Option<Branch>) -> Self {
        match b {
            Some(Branch::Reward) => Self::Reward,
            Some(Branch::Tradeoff) => Self::Tradeoff,
            Some(Branch::Cost) => Self::Cost,
            None => Self::None,
        }
    }
}

/// A served action. Values a policy does not compute are null, never zero.
#[derive(Serialize, utoipa::ToSchema)]
pub struct ServedAction {
    pub action: Vec<f32>,
    pub branch: ServedBranch,
    pub v_h_low: Option<f32>,
    pub v_h_up: Option<f32>,
    /// Q_h of the chosen action.
    pub q_h: Option<f32>,
    /// The policy id that acted (an alias resolved).
    pub policy: String,
    /// Server-side compute time.
    pub latency_us: u64,
    /// The sampling seed used (send it back to reproduce the action).
    pub seed: u64,
    /// With `return_candidates`: every candidate.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub candidates: Option<Vec<Candidate>>,
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct Candidate {
    pub action: Vec<f32>,
    pub q_h: f32,
}

impl From<Served> for ServedAction {
    fn from(s: Served) -> Self {
        let o = s.output;
        Self {
            action: o.action,
            branch: o.branch.into(),
            v_h_low: o.v_h_low,
            v_h_up: o.v_h_up,
            q_h: o.q_h,
            policy: s.policy,
            latency_us: s.latency_us,
            seed: o.seed,
            candidates: o
                .candidates
                .map(|c| c.into_iter().map(|(action, q_h)| Candidate { action, q_h }).collect()),
        }
    }
}

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AliasBody {
    /// Policy id or another alias.
    pub policy: String,
}

const POLICY: &str = "Policy id (`pol_…`) or alias";
const ALIAS: &str = "Alias name";

#[utoipa::path(get, path = "/v1/policies", tag = "policies", security(("bearer" = ["read"])), params(ListQuery),
    responses((status = 200, description = "Policies, oldest first", body = PolicyPage),
        (status = 400, description = "A bad query string", body = ErrorBody)))]
pub(super) async fn list_policies(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    RawQuery(raw): RawQuery,
) -> ApiResult<Json<PolicyPage>> {
    let q: ListQuery = query(raw)?;
    let (policies, next_cursor) = s.list_policies(q.limit, q.cursor).await?;
    Ok(Json(PolicyPage { policies, next_cursor }))
}

#[utoipa::path(get, path = "/v1/policies/{id}", tag = "policies", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = POLICY)),
    responses((status = 200, description = "The policy's manifest", body = Manifest),
        (status = 404, description = "No such policy or alias", body = ErrorBody)))]
pub(super) async fn get_policy(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    Ok(Json(s.get_policy(&id).await?))
}

#[utoipa::path(post, path = "/v1/policies/{id}/act", tag = "policies", security(("bearer" = ["infer"])),
    params(("id" = String, Path, description = POLICY)), request_body = ActBody,
    responses((status = 200, description = "The action", body = ServedAction),
        (status = 400, description = "An observation of the wrong size or a non-finite number, or a bad option", body = ErrorBody),
        (status = 404, description = "No such policy or alias", body = ErrorBody),
        (status = 429, description = "`inference.max_concurrent` calls are running", body = ErrorBody)))]
pub(super) async fn act(
    State(s): State<AppState>,
    _: Authorized<need::Infer>,
    Path(id): Path<String>,
    body: Body,
) -> ApiResult<Json<ServedAction>> {
    let b: ActBody = json_body(body).await?;
    let opts = ActRequestOptions {
        seed: b.seed,
        candidates: b.candidates,
        gate: b.gate,
        return_candidates: b.return_candidates,
    };
    let served = s.act(&id, b.observation, &opts).await?;
    tracing::info!(policy = %served.policy, branch = ?served.output.branch, latency_us = served.latency_us, "act");
    Ok(Json(served.into()))
}

#[utoipa::path(put, path = "/v1/aliases/{name}", tag = "aliases", security(("bearer" = ["write"])),
    params(("name" = String, Path, description = ALIAS)), request_body = AliasBody,
    responses((status = 200, description = "Moved, after the policy was loaded and warmed", body = AliasMoved),
        (status = 400, description = "A bad alias name, or the policy does not load", body = ErrorBody),
        (status = 404, description = "No such policy", body = ErrorBody)))]
pub(super) async fn put_alias(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    Path(name): Path<String>,
    body: Body,
) -> ApiResult<Json<AliasMoved>> {
    let b: AliasBody = json_body(body).await?;
    Ok(Json(s.move_alias(&name, &b.policy).await?))
}

#[utoipa::path(post, path = "/v1/aliases/{name}/rollback", tag = "aliases", security(("bearer" = ["write"])),
    params(("name" = String, Path, description = ALIAS)),
    responses((status = 200, description = "Moved back to where it pointed before its latest move", body = AliasMoved),
        (status = 404, description = "No such alias", body = ErrorBody),
        (status = 409, description = "The alias has no earlier target", body = ErrorBody)))]
pub(super) async fn rollback_alias(
    State(s): State<AppState>,
    _: Authorized<need::Write>,
    Path(name): Path<String>,
) -> ApiResult<Json<AliasMoved>> {
    Ok(Json(s.rollback_alias(&name).await?))
}

#[utoipa::path(get, path = "/v1/aliases/{name}", tag = "aliases", security(("bearer" = ["read"])),
    params(("name" = String, Path, description = ALIAS)),
    responses((status = 200, description = "The alias and its moves, newest first", body = AliasInfo),
        (status = 404, description = "No such alias", body = ErrorBody)))]
pub(super) async fn get_alias(
    State(s): State<AppState>,
    _: Authorized<need::Read>,
    Path(name): Path<String>,
) -> ApiResult<Json<AliasInfo>> {
    Ok(Json(s.alias_info(&name).await?))
}

#[utoipa::path(get, path = "/v1/aliases", tag = "aliases", security(("bearer" = ["read"])),
    responses((status = 200, description = "Every alias, by name", body = AliasList)))]
pub(super) async fn list_aliases(State(s): State<AppState>, _: Authorized<need::Read>) -> ApiResult<Json<AliasList>> {
    Ok(Json(s.list_aliases().await?))
}
