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
