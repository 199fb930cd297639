//! Every mutating route refuses missing, invalid, revoked and wrong-scope tokens.

use crate::common::*;
use warden::auth::{Scope, Scopes};
use warden::dataset::write::Layout;

async fn token(server: &TestServer, scopes: &[Scope]) -> String {
    server
        .warden()
        .create_token("test", Scopes(scopes.to_vec()))
        .await
        .expect("token")
        .secret
}

async fn status(
    server: &TestServer,
    method: reqwest::Method,
    path: &str,
    token: Option<&str>,
    body: Vec<u8>,
) -> (u16, serde_json::Value) {
    let mut r = server.http.request(method, server.url(path)).body(body);
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    let resp = r.send().await.unwrap();
    let s = resp.status().as_u16();
    (s, resp.json().await.unwrap_or(serde_json::Value::Null))
}

#[tokio::test]
async fn mutating_routes_need_the_right_scope() {
    let server = TestServer::start().await;
    let read = token(&server, &[Scope::Read]).await;
    let write = token(&server, &[Scope::Write]).await;
    let infer = token(&server, &[Scope::Infer]).await;
    let dataset = mcap_bytes(
        &transitions(2, 5, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let (s, v) = server.upload("seed", dataset.clone(), Some(&server.admin)).await;
    assert_eq!(s, 201);
    let id = v["id"].as_str().unwrap().to_string();
    let token_body = br#"{"name":"x","scopes":["read"]}"#.to_vec();

    use reqwest::Method as M;
    // (method, path, body, tokens that must be refused with 403)
    let routes: Vec<(M, String, Vec<u8>, Vec<&str>)> = vec![
        (
            M::POST,
            "/v1/datasets?name=x".into(),
            dataset.clone(),
            vec![&read, &infer],
        ),
        (
            M::DELETE,
            format!("/v1/datasets/{id}"),
            vec![],
            vec![&read, &write, &infer],
        ),
        (
            M::POST,
            "/v1/tokens".into(),
            token_body.clone(),
            vec![&read, &write, &infer],
        ),
        (M::GET, "/v1/tokens".into(), vec![], vec![&read, &write, &infer]),
        (
            M::DELETE,
            "/v1/tokens/tok_nope".into(),
            vec![],
            vec![&read, &write, &infer],
        ),
    ];
    for (method, path, body, refused) in &routes {
        let (s, v) = status(&server, method.clone(), path, None, body.clone()).await;
        assert_eq!(s, 401, "{method} {path} without a token: {v}");
        assert_eq!(v["error"]["code"], "unauthenticated");
        let (s, _) = status(
            &server,
            method.clone(),
            path,
            Some("wdn_not-a-real-token"),
            body.clone(),
        )
        .await;
        assert_eq!(s, 401, "{method} {path} with a bogus token");
        for t in refused {
            let (s, v) = status(&server, method.clone(), path, Some(t), body.clone()).await;
            assert_eq!(s, 403, "{method} {path}: {v}");
            assert_eq!(v["error"]["code"], "permission_denied");
        }
    }
    // Reads need `read`; a write-only token cannot list.
    assert_eq!(status(&server, M::GET, "/v1/datasets", None, vec![]).await.0, 401);
    assert_eq!(
        status(&server, M::GET, "/v1/datasets", Some(&write), vec![]).await.0,
        403
    );
    assert_eq!(
        status(&server, M::GET, "/v1/datasets", Some(&read), vec![]).await.0,
        200
    );
    assert_eq!(status(&server, M::GET, "/metrics", None, vec![]).await.0, 401);
    // Health checks are open.
    assert_eq!(status(&server, M::GET, "/livez", None, vec![]).await.0, 200);
    assert_eq!(status(&server, M::GET, "/readyz", None, vec![]).await.0, 200);
    // The dataset survived every refused delete.
    assert_eq!(server.get_json(&format!("/v1/datasets/{id}")).await.0, 200);
    // Write may upload.
    let (s, _) = server.upload("again", dataset, Some(&write)).await;
    assert_eq!(s, 200);
}

#[tokio::test]
async fn tokens_are_created_listed_and_revoked_over_rest() {
    let server = TestServer::start().await;
    let (s, v) = status(
        &server,
        reqwest::Method::POST,
        "/v1/tokens",
        Some(&server.admin),
        br#"{"name":"ci","scopes":["read","infer"]}"#.to_vec(),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let secret = v["secret"].as_str().unwrap().to_string();
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(
        status(&server, reqwest::Method::GET, "/v1/datasets", Some(&secret), vec![])
            .await
            .0,
        200
    );
    let (_, list) = status(&server, reqwest::Method::GET, "/v1/tokens", Some(&server.admin), vec![]).await;
    let listed = list["tokens"].as_array().unwrap();
    assert_eq!(listed.len(), 2);
    assert!(
        listed.iter().all(|t| t.get("secret").is_none()),
        "secrets are never listed"
    );
    let (s, _) = status(
        &server,
        reqwest::Method::DELETE,
        &format!("/v1/tokens/{id}"),
        Some(&server.admin),
        vec![],
    )
    .await;
    assert_eq!(s, 204);
    assert_eq!(
        status(&server, reqwest::Method::GET, "/v1/datasets", Some(&secret), vec![])
            .await
            .0,
        401
    );
    let (s, v) = status(
        &server,
        reqwest::Method::POST,
        "/v1/tokens",
        Some(&server.admin),
        br#"{"name":"x","scopes":["root"]}"#.to_vec(),
    )
    .await;
    assert_eq!(s, 400, "{v}");
}

#[tokio::test]
async fn first_start_writes_admin_token_file_once() {
    let server = TestServer::start().await;
    let path = server.dir.path().join("admin.token");
    let on_disk = std::fs::read_to_string(&path).unwrap();
    assert_eq!(on_disk.trim(), server.admin);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
    }
    // A second open of the same data directory creates no new token.
    assert!(server.warden().bootstrap_admin_token().await.unwrap().is_none());
}

#[tokio::test]
async fn auth_can_be_disabled_for_local_use() {
    let server = TestServer::start_with(|c| c.auth.enabled = false).await;
    assert!(server.admin.is_empty());
    let dataset = mcap_bytes(
        &transitions(1, 3, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let (s, _) = server.upload("open", dataset, None).await;
    assert_eq!(s, 201);
}

#[tokio::test]
async fn grpc_wrong_scope_is_permission_denied() {
    let server = TestServer::start().await;
    let read = token(&server, &[Scope::Read]).await;
    let mut client = warden::pb::dataset_service_client::DatasetServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let mut req = tonic::Request::new(futures_util::stream::iter(vec![warden::pb::UploadChunk {
        name: "x".into(),
        data: vec![],
    }]));
    req.metadata_mut()
        .insert("authorization", format!("Bearer {read}").parse().unwrap());
    assert_eq!(
        client.upload(req).await.unwrap_err().code(),
        tonic::Code::PermissionDenied
    );
    let mut req = tonic::Request::new(warden::pb::DeleteDatasetRequest { id: "ds_x".into() });
    req.metadata_mut()
        .insert("authorization", format!("Bearer {read}").parse().unwrap());
    assert_eq!(
        client.delete(req).await.unwrap_err().code(),
        tonic::Code::PermissionDenied
    );
}

#[tokio::test]
async fn every_route_refuses_a_caller_without_its_scope() {
    let server = TestServer::start().await;
    let all_but = |s: Scope| {
        [Scope::Read, Scope::Write, Scope::Infer]
            .into_iter()
            .filter(move |x| *x != s)
            .collect::<Vec<_>>()
    };
    use reqwest::Method as M;
    // Every REST route that takes a token, as the OpenAPI document names it, with the scope it
    // needs; ids need not exist, since the scope is checked before anything is looked up or read.
    let routes = [
        (M::GET, "/metrics", Scope::Read),
        (M::GET, "/v1/datasets", Scope::Read),
        (M::POST, "/v1/datasets", Scope::Write),
        (M::GET, "/v1/datasets/{id}", Scope::Read),
        (M::DELETE, "/v1/datasets/{id}", Scope::Admin),
        (M::GET, "/v1/jobs", Scope::Read),
        (M::POST, "/v1/jobs", Scope::Write),
        (M::GET, "/v1/jobs/{id}", Scope::Read),
        (M::POST, "/v1/jobs/{id}/cancel", Scope::Write),
        (M::GET, "/v1/jobs/{id}/events", Scope::Read),
        (M::GET, "/v1/jobs/{id}/metrics", Scope::Read),
        (M::GET, "/v1/jobs/{id}/checkpoints", Scope::Read),
        (M::GET, "/v1/jobs/{id}/rollouts", Scope::Read),
        (M::GET, "/v1/policies", Scope::Read),
        (M::GET, "/v1/policies/{id}", Scope::Read),
        (M::POST, "/v1/policies/{id}/act", Scope::Infer),
        (M::GET, "/v1/aliases", Scope::Read),
        (M::GET, "/v1/aliases/{name}", Scope::Read),
        (M::PUT, "/v1/aliases/{name}", Scope::Write),
        (M::POST, "/v1/aliases/{name}/rollback", Scope::Write),
        (M::GET, "/v1/tokens", Scope::Admin),
        (M::POST, "/v1/tokens", Scope::Admin),
        (M::DELETE, "/v1/tokens/{id}", Scope::Admin),
    ];
    // The served document lists exactly these, each with its scope.
    let (s, doc) = server.get_json("/openapi.json").await;
    assert_eq!(s, 200, "{doc}");
    let mut documented = Vec::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for (method, op) in item.as_object().expect("path item") {
            if let Some(req) = op["security"].as_array() {
                let scopes = req[0]["bearer"].clone();
                documented.push((method.to_uppercase(), path.clone(), scopes));
            }
        }
    }
    let scope_name = |s: Scope| serde_json::to_value(s).unwrap();
    let mut expected: Vec<_> = routes
        .iter()
        .map(|(m, p, s)| (m.to_string(), p.to_string(), serde_json::json!([scope_name(*s)])))
        .collect();
    documented.sort_by(|a, b| (&a.0, &a.1).cmp(&(&b.0, &b.1)));
    expected.sort_by(|a, b| (&a.0, &a.1).cmp(&(&b.0, &b.1)));
    assert_eq!(documented, expected, "the OpenAPI document's secured routes and scopes");
    let routes = routes.map(|(m, p, s)| {
        let path = p.replace("{id}", "x_x").replace("{name}", "a");
        let path = if p == "/v1/datasets" && m == M::POST {
            format!("{path}?name=x")
        } else {
            path
        };
        (m, path, s)
    });
    for (method, path, needs) in &routes {
        let (method, path, needs) = (method.clone(), path.as_str(), *needs);
        let (s, v) = status(&server, method.clone(), path, None, vec![]).await;
        assert_eq!(s, 401, "{method} {path} without a token: {v}");
        let others = token(&server, &all_but(needs)).await;
        let (s, v) = status(&server, method.clone(), path, Some(&others), vec![]).await;
        assert_eq!(s, 403, "{method} {path} without {needs:?}: {v}");
        assert_eq!(v["error"]["code"], "permission_denied");
        // With the scope, the call gets past authorization (404, 400, … but not 401/403).
        let holder = token(&server, &[needs]).await;
        let (s, v) = status(&server, method.clone(), path, Some(&holder), vec![]).await;
        assert!(s != 401 && s != 403, "{method} {path} with {needs:?}: {s} {v}");
    }
}

/// The document a client generator reads: `GET /openapi.json` needs no token and is what
/// `docs/openapi.json` holds (regenerate: `warden openapi > docs/openapi.json`).
#[tokio::test]
async fn the_served_api_document_is_the_committed_one() {
    let server = TestServer::start().await;
    let resp = server.http.get(server.url("/openapi.json")).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    let served: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(served["openapi"], "3.1.0");
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/openapi.json");
    let committed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).expect("docs/openapi.json is JSON");
    assert!(
        served == committed,
        "docs/openapi.json differs from the served document; regenerate it: warden openapi > docs/openapi.json"
    );
}
