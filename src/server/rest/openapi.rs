//! The REST API's OpenAPI 3.1 document, generated from the handlers' annotations and the
//! wire types; served at `/openapi.json` and committed as `docs/openapi.json`.

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{ContentBuilder, Ref, RefOr, ResponseBuilder};
use utoipa::{Modify, OpenApi, PartialSchema};

use super::{datasets, health, jobs, policies, tokens};
use crate::error::ErrorBody;

#[derive(OpenApi)]
#[openapi(
    info(title = "Warden", description = "Safe offline reinforcement learning: datasets, training jobs, policies and \
        their actions. Errors are `{\"error\": {\"code\", \"message\"}}`; the scope each route needs is its \
        security requirement's (docs/api.md)."),
    paths(
        health::livez, health::readyz, health::metrics, document,
        datasets::upload_dataset, datasets::list_datasets, datasets::get_dataset, datasets::delete_dataset,
        jobs::submit_job, jobs::list_jobs, jobs::get_job, jobs::cancel_job, jobs::job_events,
        jobs::job_metrics, jobs::job_checkpoints, jobs::job_rollouts,
        policies::list_policies, policies::get_policy, policies::act,
        policies::list_aliases, policies::get_alias, policies::put_alias, policies::rollback_alias,
        tokens::create_token, tokens::list_tokens, tokens::revoke_token,
    ),
    modifiers(&Auth),
    tags(
        (name = "health", description = "Liveness, readiness, metrics, this document"),
        (name = "datasets", description = "Offline datasets (MCAP, docs/dataset-contract.md)"),
        (name = "jobs", description = "Training and evaluation jobs (docs/jobs.md)"),
        (name = "policies", description = "Trained policies and their actions (docs/serving.md)"),
        (name = "aliases", description = "Names that point at policies"),
        (name = "tokens", description = "API tokens (admin)"),
    )
)]
pub struct ApiDoc;

/// Bearer tokens, and the 401 / 403 answers every route that takes one can give.
struct Auth;

const UNAUTHENTICATED: &str = "Unauthenticated";
const PERMISSION_DENIED: &str = "PermissionDenied";

impl Modify for Auth {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        let error = |what: &str| {
            ResponseBuilder::new()
                .description(what)
                .content(
                    "application/json",
                    ContentBuilder::new().schema(Some(ErrorBody::schema())).build(),
                )
                .build()
        };
        let components = doc.components.get_or_insert_with(Default::default);
        components.security_schemes.insert(
            "bearer".into(),
            RefOr::T(SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "`Authorization: Bearer <secret>`; the requirement lists the scope the route needs",
                    ))
                    .build(),
            )),
        );
        components
            .responses
            .insert(UNAUTHENTICATED.into(), RefOr::T(error("No token, or not a valid one")));
        components.responses.insert(
            PERMISSION_DENIED.into(),
            RefOr::T(error("The token lacks the route's scope")),
        );
        for item in doc.paths.paths.values_mut() {
            for op in [&mut item.get, &mut item.put, &mut item.post, &mut item.delete]
                .into_iter()
                .flatten()
            {
                if op.security.is_some() {
                    let r = &mut op.responses.responses;
                    r.insert("401".into(), RefOr::Ref(Ref::from_response_name(UNAUTHENTICATED)));
                    r.insert("403".into(), RefOr::Ref(Ref::from_response_name(PERMISSION_DENIED)));
                }
            }
        }
    }
}

/// The document as committed in `docs/openapi.json` (pretty, one trailing newline).
pub fn document_text() -> String {
    let mut text = ApiDoc::openapi().to_pretty_json().unwrap_or_default();
    text.push('\n');
    text
}

#[utoipa::path(get, path = "/openapi.json", tag = "health",
    responses((status = 200, description = "This document", content_type = "application/json")))]
pub(super) async fn document() -> impl axum::response::IntoResponse {
    // Built once: the document is fixed at compile time.
    static TEXT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let text = TEXT.get_or_init(|| ApiDoc::openapi().to_json().unwrap_or_default());
    ([(axum::http::header::CONTENT_TYPE, "application/json")], text.as_str())
}
