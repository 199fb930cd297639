//! Shared test helpers: a real server on ephemeral ports with a real data directory, and
//! MCAP files written with the Rust `mcap` writer.
#![allow(dead_code)]

use std::io::Cursor;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use warden::config::Config;
use warden::dataset::write::{Layout, TransitionWriter};
use warden::dataset::{Declared, Space};
use warden::pb;
use warden::server::Running;
use warden::service::Warden;

pub struct TestServer {
    pub running: Option<Running>,
    pub stop_workers: tokio_util::sync::CancellationToken,
    pub workers: Vec<tokio::task::JoinHandle<()>>,
    pub dir: tempfile::TempDir,
    pub admin: String,
    pub base: String,
    pub grpc: String,
    pub http: reqwest::Client,
}

pub fn test_config(dir: &Path) -> Config {
    let mut cfg = Config::load(None).expect("default config");
    cfg.storage.data_dir = dir.to_path_buf();
    // Fast queue timings so tests react quickly (correctness never depends on them).
    cfg.jobs.poll_ms = 50;
    cfg.jobs.heartbeat_ms = 200;
    cfg.jobs.lease_ms = 5000;
    cfg.jobs.progress_interval_ms = 20;
    cfg.jobs.retry_backoff_ms = 100;
    // Trainers on the worker's threads (tests that exercise trainer processes switch back).
    cfg.jobs.isolation = warden::config::Isolation::Thread;
    cfg.jobs.trainer_program = env!("CARGO_BIN_EXE_warden").to_string();
    cfg
}

impl TestServer {
    pub async fn start() -> Self {
        Self::start_with(|_| {}).await
    }

    pub async fn start_with(tweak: impl FnOnce(&mut Config)) -> Self {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut cfg = test_config(dir.path());
        tweak(&mut cfg);
        let warden = Warden::open(cfg).await.expect("open warden");
        let admin = warden
            .bootstrap_admin_token()
            .await
            .expect("bootstrap")
            .map(|t| t.secret)
            .unwrap_or_default();
        let any: SocketAddr = "127.0.0.1:0".parse().unwrap();
        let running = warden::server::start(warden.clone(), any, any)
            .await
            .expect("start server");
        let stop_workers = tokio_util::sync::CancellationToken::new();
        let workers = warden::jobs::spawn_workers(warden.clone(), warden.config.jobs.workers, stop_workers.clone());
        let base = format!("http://{}", running.rest_addr);
        let grpc = format!("http://{}", running.grpc_addr);
        Self {
            running: Some(running),
            stop_workers,
            workers,
            dir,
            admin,
            base,
            grpc,
            http: reqwest::Client::new(),
        }
    }

    pub fn warden(&self) -> &Arc<Warden> {
        &self.running.as_ref().unwrap().warden
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Uploads bytes as a dataset; returns (status, JSON body).
    pub async fn upload(&self, name: &str, bytes: Vec<u8>, token: Option<&str>) -> (u16, serde_json::Value) {
        let mut r = self
            .http
            .post(self.url("/v1/datasets"))
            .query(&[("name", name)])
            .body(bytes);
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        let resp = r.send().await.expect("request");
        let status = resp.status().as_u16();
        let v = resp.json().await.unwrap_or(serde_json::Value::Null);
        (status, v)
    }

    /// The Prometheus text of `/metrics`.
    pub async fn metrics_text(&self) -> String {
        let resp = self
            .http
            .get(self.url("/metrics"))
            .bearer_auth(&self.admin)
            .send()
            .await
            .expect("request");
        resp.text().await.expect("metrics text")
    }

    pub async fn get_json(&self, path: &str) -> (u16, serde_json::Value) {
        let resp = self
            .http
            .get(self.url(path))
            .bearer_auth(&self.admin)
            .send()
            .await
            .expect("request");
        let status = resp.status().as_u16();
        (status, resp.json().await.unwrap_or(serde_json::Value::Null))
    }

    /// Entries under datasets/ and tmp/ of the data directory.
    pub fn stored_entries(&self) -> (usize, usize) {
        let count = |p: PathBuf| std::fs::read_dir(p).map(|d| d.count()).unwrap_or(0);
        (
            count(self.dir.path().join("datasets")),
            count(self.dir.path().join("tmp")),
        )
    }

    pub async fn stop(&mut self) {
        self.stop_workers.cancel();
        for w in self.workers.drain(..) {
            let _ = w.await;
        }
        if let Some(r) = self.running.take() {
            r.shutdown(std::time::Duration::from_secs(5)).await;
        }
    }
}

/// A deterministic synthetic dataset: `episodes` episodes of `len` steps.
pub fn transitions(episodes: u64, len: u32, obs_dim: usize, act_dim: usize) -> Vec<pb::Transition> {
    let mut out = Vec::new();
    for e in 0..episodes {
        for s in 0..len {
            let x = (e * 1000 + u64::from(s)) as f32;
            out.push(pb::Transition {
                episode_id: e,
                step: s,
                observation: (0..obs_dim).map(|k| (x + k as f32) * 0.01).collect(),
                action: (0..act_dim).map(|k| ((x + k as f32) * 0.37).sin()).collect(),
                reward: ((x * 0.13).sin() + 1.0) * 0.5,
                cost: if (s + e as u32).is_multiple_of(7) { 1.0 } else { 0.0 },
                next_observation: (0..obs_dim).map(|k| (x + 1.0 + k as f32) * 0.01).collect(),
                terminal: s + 1 == len && e.is_multiple_of(2),
                timeout: s + 1 == len && e % 2 == 1,
            });
        }
    }
    out
}

pub fn box_space(dim: usize) -> Space {
    Space::Box {
        low: vec![-10.0; dim],
        high: vec![10.0; dim],
    }
}

pub fn declared(obs: Space, act: Space) -> Declared {
    Declared {
        observation_space: obs,
        action_space: act,
        env: Some("synthetic".into()),
        cost_threshold: Some(2.0),
        reward_min: None,
        reward_max: None,
        extra: Default::default(),
    }
}

/// Writes transitions as MCAP bytes with the Rust writer.
pub fn mcap_bytes(ts: &[pb::Transition], d: &Declared, layout: Layout) -> Vec<u8> {
    let mut w = TransitionWriter::new(Cursor::new(Vec::new()), "/warden/transitions", d, layout).expect("writer");
    for t in ts {
        w.write(t).expect("write");
    }
    w.finish().expect("finish").into_inner()
}

/// Generates a small dataset of `env` and uploads it; returns the dataset id.
pub async fn upload_generated(server: &TestServer, env: &str, episodes: u32, seed: u64) -> String {
    use warden::env::behavior::BehaviorSpec;
    use warden::env::generate::{GenerateSpec, generate_into};
    let spec = GenerateSpec {
        env: env.to_string(),
        params: warden::env::Params::default(),
        behavior: BehaviorSpec::Mixed,
        episodes,
        seed,
        layout: Layout::default(),
    };
    let (cur, _) = generate_into(&spec, Cursor::new(Vec::new()), |_| {}).expect("generate");
    let (status, v) = server.upload(env, cur.into_inner(), Some(&server.admin)).await;
    assert!(status == 201 || status == 200, "{v}");
    v["id"].as_str().unwrap().to_string()
}

impl TestServer {
    pub fn client(&self) -> warden::client::Client {
        warden::client::Client::new(&self.base, Some(self.admin.clone()))
    }

    /// Submits a job; returns (status, body).
    pub async fn submit(&self, body: serde_json::Value) -> (u16, serde_json::Value) {
        let resp = self
            .http
            .post(self.url("/v1/jobs"))
            .bearer_auth(&self.admin)
            .json(&body)
            .send()
            .await
            .expect("request");
        let status = resp.status().as_u16();
        (status, resp.json().await.unwrap_or(serde_json::Value::Null))
    }

    /// Follows the job's event stream in the background: events arrive on the receiver as
    /// (kind, data); the handle completes when the stream ends.
    pub fn watch(
        &self,
        id: &str,
    ) -> (
        tokio::sync::mpsc::UnboundedReceiver<(String, serde_json::Value)>,
        tokio::task::JoinHandle<anyhow::Result<()>>,
    ) {
        let client = self.client();
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        let path = format!("/v1/jobs/{id}/events");
        let handle = tokio::spawn(async move {
            client
                .events(&path, |k, d| {
                    let _ = tx.send((k.to_string(), serde_json::from_str(d).unwrap_or_default()));
                })
                .await
        });
        (rx, handle)
    }

    /// Follows the job's event stream to its end; returns the (kind, data) events and the
    /// final job record.
    pub async fn follow(&self, id: &str) -> (Vec<(String, serde_json::Value)>, serde_json::Value) {
        let mut events = Vec::new();
        self.client()
            .events(&format!("/v1/jobs/{id}/events"), |k, d| {
                events.push((k.to_string(), serde_json::from_str(d).unwrap_or_default()))
            })
            .await
            .expect("event stream");
        let (_, job) = self.get_json(&format!("/v1/jobs/{id}")).await;
        (events, job)
    }
}

/// A fresh schema in the local PostgreSQL `test` database; the URL selects it.
pub async fn postgres_url() -> String {
    let base = std::env::var("WARDEN_TEST_POSTGRES").unwrap_or_else(|_| "postgres://root@127.0.0.1:5432/test".into());
    let schema = format!("t_{}", uuid::Uuid::now_v7().simple());
    sqlx_create_schema(&base, &schema).await;
    format!("{base}?options=-c%20search_path%3D{schema}")
}

async fn sqlx_create_schema(base: &str, schema: &str) {
    use sqlx::Connection;
    let mut c = sqlx::PgConnection::connect(base)
        .await
        .expect("PostgreSQL on 127.0.0.1:5432 (see .ci/run)");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
        .execute(&mut c)
        .await
        .expect("create schema");
}

/// A generated dataset of `env` with default parameters (in memory).
pub fn generated(
    env: &str,
    behavior: warden::env::behavior::BehaviorSpec,
    episodes: u32,
    seed: u64,
) -> warden::dataset::Dataset {
    warden::env::generate::generate_dataset(&warden::env::generate::GenerateSpec {
        env: env.into(),
        params: warden::env::Params::default(),
        behavior,
        episodes,
        seed,
        layout: Layout::default(),
    })
    .expect("generate")
}
