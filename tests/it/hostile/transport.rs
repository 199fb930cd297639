//! Transport limits before authentication: connections that never finish their headers are
//! closed, a body is not read before the token is checked, and an idle upload is cut off and
//! releases its slot — while other clients keep being served.

use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use warden::dataset::write::Layout;

use crate::common::*;

/// Generous bound for the server's 1 s timeouts below; only a hang reaches it.
const HANG: Duration = Duration::from_secs(15);

/// Reads until the server closes the connection; returns what it sent.
async fn read_to_close(c: &mut TcpStream) -> Option<String> {
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    let read = async {
        loop {
            match c.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => out.extend_from_slice(&buf[..n]),
            }
        }
    };
    tokio::time::timeout(HANG, read).await.ok()?;
    Some(String::from_utf8_lossy(&out).into_owned())
}

fn rest_addr(server: &TestServer) -> String {
    server.base.trim_start_matches("http://").to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_open_requests_are_closed_while_others_are_served() {
    let server = TestServer::start_with(|c| c.server.header_read_timeout_secs = 1).await;
    let addr = rest_addr(&server);
    let mut half_open = Vec::new();
    for _ in 0..300 {
        let mut c = TcpStream::connect(&addr).await.unwrap();
        c.write_all(b"GET /livez HTTP/1.1\r\nHost: warden\r\n").await.unwrap();
        half_open.push(c);
    }
    // Another client is answered while the 300 hang.
    let (status, v) = server.get_json("/livez").await;
    assert_eq!(status, 200, "{v}");
    for (i, c) in half_open.iter_mut().enumerate() {
        assert!(
            read_to_close(c).await.is_some(),
            "half-open connection {i} was not closed by the server"
        );
    }
    // A new connection: the pooled one from the first request sat idle past the same 1 s
    // timeout, and the server may close it just as the client reuses it.
    let fresh = reqwest::Client::builder().pool_max_idle_per_host(0).build().unwrap();
    let status = fresh.get(server.url("/livez")).send().await.unwrap().status();
    assert_eq!(status, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_token_is_checked_before_a_body_is_read() {
    let server = TestServer::start().await;
    let mut c = TcpStream::connect(rest_addr(&server)).await.unwrap();
    // Headers promising a megabyte that never comes, and no token.
    c.write_all(
        b"POST /v1/jobs HTTP/1.1\r\nHost: warden\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n",
    )
    .await
    .unwrap();
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(HANG, c.read(&mut buf))
        .await
        .expect("answered without waiting for the body")
        .unwrap();
    let head = String::from_utf8_lossy(&buf[..n]);
    assert!(head.starts_with("HTTP/1.1 401"), "{head}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_upload_is_cut_off_and_releases_its_slot() {
    let server = TestServer::start_with(|c| {
        c.server.request_idle_timeout_secs = 1;
        c.datasets.max_concurrent_uploads = 1;
    })
    .await;
    let mut c = TcpStream::connect(rest_addr(&server)).await.unwrap();
    let head = format!(
        "POST /v1/datasets?name=stalled HTTP/1.1\r\nHost: warden\r\nAuthorization: Bearer {}\r\nContent-Length: 100000\r\n\r\n",
        server.admin
    );
    c.write_all(head.as_bytes()).await.unwrap();
    c.write_all(warden::dataset::decode::MAGIC).await.unwrap();
    let reply = read_to_close(&mut c)
        .await
        .expect("the stalled upload is answered and closed");
    assert!(reply.starts_with("HTTP/1.1 400"), "{reply}");
    assert!(reply.contains("server.request_idle_timeout_secs"), "{reply}");
    // Its slot is free again: the next upload is taken.
    let ok = mcap_bytes(
        &transitions(2, 5, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let (status, v) = server.upload("next", ok, Some(&server.admin)).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(server.stored_entries(), (1, 0), "the stalled upload left nothing");
}

/// A self-signed identity for 127.0.0.1 / localhost, written to `dir`: (cert PEM, cert path,
/// key path).
fn self_signed(dir: &std::path::Path) -> (String, std::path::PathBuf, std::path::PathBuf) {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
    (ck.cert.pem(), cert, key)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_both_listeners_and_refuses_plain_text() {
    let certs = tempfile::tempdir().unwrap();
    let (pem, cert, key) = self_signed(certs.path());
    let (c, k) = (cert.clone(), key.clone());
    let server = TestServer::start_with(move |cfg| {
        cfg.server.tls_cert = c;
        cfg.server.tls_key = k;
    })
    .await;
    let rest = rest_addr(&server);
    let trusting = reqwest::Client::builder()
        .add_root_certificate(reqwest::Certificate::from_pem(pem.as_bytes()).unwrap())
        .build()
        .unwrap();
    let resp = trusting
        .get(format!("https://{rest}/v1/datasets"))
        .bearer_auth(&server.admin)
        .send()
        .await
        .expect("an HTTPS request to a trusted certificate");
    assert_eq!(resp.status(), 200);
    // Plain HTTP on the TLS port gets no HTTP answer.
    let plain = reqwest::Client::new().get(format!("http://{rest}/livez")).send().await;
    assert!(plain.is_err(), "plain HTTP was answered: {plain:?}");
    // A client that does not trust the certificate is refused in the handshake.
    let untrusting = reqwest::Client::new().get(format!("https://{rest}/livez")).send().await;
    assert!(untrusting.is_err(), "{untrusting:?}");

    let grpc = server.grpc.trim_start_matches("http://").to_string();
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&pem))
        .domain_name("localhost");
    let channel = tonic::transport::Channel::from_shared(format!("https://{grpc}"))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .expect("a gRPC channel over TLS");
    let reply = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest { service: String::new() })
        .await
        .expect("health over TLS");
    assert_eq!(
        reply.into_inner().status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    let plain = tonic::transport::Channel::from_shared(format!("http://{grpc}"))
        .unwrap()
        .connect()
        .await;
    if let Ok(channel) = plain {
        let r = tonic_health::pb::health_client::HealthClient::new(channel)
            .check(tonic_health::pb::HealthCheckRequest { service: String::new() })
            .await;
        assert!(r.is_err(), "plain-text gRPC was answered");
    }

    // Half a configuration is refused at start, naming the missing key.
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config(dir.path());
    cfg.server.tls_cert = cert;
    let warden = warden::service::Warden::open(cfg).await.unwrap();
    let any: std::net::SocketAddr = "127.0.0.1:0".parse().unwrap();
    let err = warden::server::start(warden, any, any).await.err().expect("refused");
    assert!(err.to_string().contains("server.tls_key"), "{err}");
    let _ = key;
}
