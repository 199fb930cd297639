//! A small REST client for the CLI (and the demo): the same API scripts use.

use std::path::Path;

use anyhow::{Context, Result, bail};
use futures_util::TryStreamExt;
use serde_json::Value;

pub struct Client {
    base: String,
    token: Option<String>,
    http: reqwest::Client,
}

/// HTTPS trusts the system's roots (or `SSL_CERT_FILE`); a store that cannot be read leaves
/// plain HTTP working instead of failing every command.
fn http_client() -> reqwest::Client {
    // Below the server's default keep-alive (`server.header_read_timeout_secs`, 10 s), so a
    // pooled connection is not reused just as the server closes it.
    let idle = std::time::Duration::from_secs(5);
    reqwest::Client::builder()
        .pool_idle_timeout(idle)
        .build()
        .or_else(|_| {
            reqwest::Client::builder()
                .pool_idle_timeout(idle)
                .tls_built_in_native_certs(false)
                .build()
        })
        .unwrap_or_default()
}

impl Client {
    pub fn new(base: &str, token: Option<String>) -> Self {
        Self {
            base: base.trim_end_matches('/').to_string(),
            token,
            http: http_client(),
        }
    }

    fn req(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        // The caller's trace continues on the server (when this process traces: OTLP on).
        let mut headers = reqwest::header::HeaderMap::new();
        crate::telemetry::trace_context::inject(&tracing::Span::current(), &mut headers);
        let r = self
            .http
            .request(method, format!("{}{path}", self.base))
            .headers(headers);
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    async fn json(resp: reqwest::Response) -> Result<(u16, Value)> {
        let status = resp.status().as_u16();
        let text = resp.text().await.context("reading the response")?;
        let v: Value = if text.is_empty() {
            Value::Null
        } else {
            serde_json::from_str(&text).unwrap_or(Value::String(text))
        };
        if status >= 400 {
            let msg = v
                .pointer("/error/message")
                .and_then(Value::as_str)
                .map(str::to_string)
                .unwrap_or_else(|| v.to_string());
            let code = v.pointer("/error/code").and_then(Value::as_str).unwrap_or("error");
            bail!("server answered {status} ({code}): {msg}");
        }
        Ok((status, v))
    }

    async fn send(&self, r: reqwest::RequestBuilder) -> Result<(u16, Value)> {
        let resp = r
            .send()
            .await
            .with_context(|| format!("cannot reach the Warden server at {}", self.base))?;
        Self::json(resp).await
    }

    /// Streams a file to `POST /v1/datasets`; `progress` is called with bytes sent so far.
    pub async fn upload_dataset(
        &self,
        file: &Path,
        name: &str,
        progress: impl Fn(u64) + Send + Sync + 'static,
    ) -> Result<(u16, Value)> {
        let f = tokio::fs::File::open(file)
            .await
            .with_context(|| format!("opening {}", file.display()))?;
        let len = f.metadata().await?.len();
        let mut sent = 0u64;
        let stream = tokio_util::io::ReaderStream::with_capacity(f, 1 << 20).inspect_ok(move |chunk| {
            sent += chunk.len() as u64;
            progress(sent);
        });
        let body = reqwest::Body::wrap_stream(stream);
        let r = self
            .req(reqwest::Method::POST, "/v1/datasets")
            .query(&[("name", name)])
            .header(reqwest::header::CONTENT_LENGTH, len)
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .body(body);
        self.send(r).await
    }

    pub async fn get(&self, path: &str) -> Result<Value> {
        Ok(self.send(self.req(reqwest::Method::GET, path)).await?.1)
    }

    pub async fn delete(&self, path: &str) -> Result<()> {
        self.send(self.req(reqwest::Method::DELETE, path)).await?;
        Ok(())
    }
}

impl Client {
    pub async fn post_json(&self, path: &str, body: &Value) -> Result<(u16, Value)> {
        let r = self.req(reqwest::Method::POST, path);
        let r = if body.is_null() { r } else { r.json(body) };
        self.send(r).await
    }

    /// Reads a Server-Sent Events stream, calling `on_event(kind, data)` per event, until the
    /// server closes it.
    pub async fn events(&self, path: &str, mut on_event: impl FnMut(&str, &str)) -> Result<()> {
        let resp = self
            .req(reqwest::Method::GET, path)
            .header(reqwest::header::ACCEPT, "text/event-stream")
            .send()
            .await
            .with_context(|| format!("cannot reach the Warden server at {}", self.base))?;
        if resp.status().as_u16() >= 400 {
            Self::json(resp).await?;
            return Ok(());
        }
        let mut stream = resp.bytes_stream();
        let (mut buf, mut kind, mut data) = (String::new(), String::from("message"), String::new());
        while let Some(chunk) = futures_util::StreamExt::next(&mut stream).await {
            buf.push_str(&String::from_utf8_lossy(&chunk.context("reading the event stream")?));
            while let Some(nl) = buf.find('\n') {
                let line = buf[..nl].trim_end_matches('\r').to_string();
                buf.drain(..=nl);
                if line.is_empty() {
                    if !data.is_empty() {
                        on_event(&kind, &data);
                    }
                    kind = "message".into();
                    data.clear();
                } else if let Some(v) = line.strip_prefix("event:") {
                    kind = v.trim().to_string();
                } else if let Some(v) = line.strip_prefix("data:") {
                    if !data.is_empty() {
                        data.push('\n');
                    }
                    data.push_str(v.strip_prefix(' ').unwrap_or(v));
                }
            }
        }
        Ok(())
    }
}
