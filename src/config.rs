//! Typed settings: the embedded `config/default.toml`, then `--config FILE`, then
//! `WARDEN__SECTION__KEY` environment variables; validated at start with the key named.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use figment::Figment;
use figment::providers::{Env, Format, Toml};
use serde::{Deserialize, Serialize};

/// The documented defaults, compiled in so the binary runs without the repository.
pub const DEFAULT_TOML: &str = include_str!("../config/default.toml");

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub server: ServerConfig,
    pub storage: StorageConfig,
    pub auth: AuthConfig,
    pub datasets: DatasetsConfig,
    pub log: LogConfig,
    pub jobs: JobsConfig,
    pub compute: ComputeConfig,
    pub inference: InferenceConfig,
    pub telemetry: TelemetryConfig,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TelemetryConfig {
    /// Distinct `policy` label values of the act metrics; beyond it calls count as `other`.
    pub max_policy_labels: usize,
    /// Where spans are exported over OTLP (e.g. `http://collector:4317` for gRPC,
    /// `http://collector:4318` for HTTP); empty = no export.
    pub otlp_endpoint: String,
    pub otlp_protocol: OtlpProtocol,
    /// `service.name` of the exported spans.
    pub service_name: String,
    /// Share of new traces sampled (parent-based: a request whose caller sampled it is kept).
    pub sample_ratio: f64,
    /// Spans waiting for export at most; beyond it they are dropped and counted
    /// (`warden_otlp_spans_dropped_total`), never waited for.
    pub max_queued_spans: usize,
    /// Share of an ActStream's steps traced as `policy.act` children of the stream's span (the
    /// first step always); the stream span counts every step.
    pub stream_step_ratio: f64,
}

/// The OTLP transport: gRPC (port 4317 by convention) or HTTP with protobuf bodies (4318).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OtlpProtocol {
    Grpc,
    Http,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InferenceConfig {
    pub max_concurrent: u32,
    /// Observations one ActBatch may carry.
    pub max_batch: usize,
    /// Observations × candidates one call may ask to compute (FISOR/SDQC sample candidates).
    pub max_batch_candidates: usize,
    /// Policies kept loaded (least recently used evicted; aliases' targets never).
    pub max_loaded_policies: usize,
    /// An ActStream with no request for this long is closed (seconds).
    pub stream_idle_timeout_secs: u64,
    /// Requests one ActStream may carry.
    pub max_stream_requests: u64,
    /// Aliases loaded and warmed at start; `/readyz` is not ready until they all are.
    #[serde(default)]
    pub startup_aliases: Vec<String>,
    /// `fast` (frozen f32 networks and GEMM kernels) or `burn` (the reference modules).
    #[serde(default)]
    pub engine: crate::algo::nn::frozen::Engine,
    /// Fast engine: threads one action's candidates are split across for large policies.
    #[serde(default = "two")]
    pub candidate_threads: usize,
}

fn two() -> usize {
    2
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobsConfig {
    pub workers: u32,
    pub lease_ms: u64,
    pub heartbeat_ms: u64,
    pub poll_ms: u64,
    pub retry_backoff_ms: u64,
    pub keep_checkpoints: u32,
    pub progress_interval_ms: u64,
    pub default_max_attempts: u32,
    /// A job whose estimated memory exceeds this is refused at submission; 0: half of the
    /// machine's RAM. Also the trainer process's address-space limit (plus headroom).
    pub max_job_memory_bytes: u64,
    /// Where a trainer runs: `process` (a child process of the worker; a crash fails the
    /// attempt, not the server) or `thread` (inside the worker, for tests and debugging).
    pub isolation: Isolation,
    /// Trainer process deaths (signal, abort, non-zero exit) after which a job fails for good.
    pub max_crashes: u32,
    /// The `warden` executable trainer processes run; empty: this executable.
    pub trainer_program: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Isolation {
    Process,
    Thread,
}

/// The machine's RAM, from /proc/meminfo (None where it cannot be read).
pub fn machine_ram_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

impl JobsConfig {
    /// `max_job_memory_bytes` resolved (0: half the RAM; 8 GiB where RAM is unknown).
    pub fn job_memory_limit(&self) -> u64 {
        match self.max_job_memory_bytes {
            0 => machine_ram_bytes().map_or(8 << 30, |r| r / 2),
            n => n,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComputeConfig {
    pub backend: crate::algo::ComputeBackend,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    pub rest_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub shutdown_grace_secs: u64,
    /// REST: a connection that has not sent its request headers within this is closed.
    pub header_read_timeout_secs: u64,
    /// REST: a request body that sends nothing for this long is cut off.
    pub request_idle_timeout_secs: u64,
    /// REST: connections served at once (more wait in the listen backlog).
    pub max_connections: usize,
    /// Job watchers (WatchJob, SSE events) open at once; more are refused with 429.
    pub max_watchers: usize,
    /// PEM certificate chain and private key; both empty: plain TCP on both listeners.
    pub tls_cert: std::path::PathBuf,
    pub tls_key: std::path::PathBuf,
    pub grpc: GrpcLimits,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GrpcLimits {
    /// HTTP/2 streams one connection may have open.
    pub max_concurrent_streams: u32,
    /// HTTP/2 keep-alive pings: every this many seconds, dropped after the timeout unanswered.
    pub keepalive_secs: u64,
    pub keepalive_timeout_secs: u64,
    /// A call that has not produced its response within this is cancelled (streams' items
    /// after the response starts are not bounded by it).
    pub request_timeout_secs: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StorageConfig {
    pub data_dir: PathBuf,
    pub database_url: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuthConfig {
    pub enabled: bool,
    /// With auth off, listening on a non-loopback address is refused unless this is set.
    pub allow_insecure_remote: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetsConfig {
    pub max_upload_bytes: u64,
    pub max_concurrent_uploads: u32,
    pub transitions_topic: String,
    pub default_page_size: u32,
    pub max_page_size: u32,
    pub max_decoded_bytes: u64,
    pub max_observation_dim: usize,
    pub max_action_dim: usize,
    pub max_discrete_n: u64,
}

impl DatasetsConfig {
    /// What an uploaded or inspected file may make the decoder hold.
    pub fn decode_limits(&self) -> crate::dataset::Limits {
        crate::dataset::Limits {
            max_decoded_bytes: self.max_decoded_bytes,
            max_observation_dim: self.max_observation_dim,
            max_action_dim: self.max_action_dim,
            max_discrete_n: self.max_discrete_n,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Pretty,
    Json,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    pub format: LogFormat,
    pub filter: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("configuration file {0} does not exist")]
    MissingFile(PathBuf),
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

impl Config {
    /// Loads the layered configuration (defaults, optional file, environment).
    pub fn load(file: Option<&Path>) -> Result<Self, ConfigError> {
        let mut fig = Figment::from(Toml::string(DEFAULT_TOML));
        // The OpenTelemetry SDKs' standard variables, under the file and WARDEN__ variables.
        for (var, key) in [
            ("OTEL_EXPORTER_OTLP_ENDPOINT", "telemetry.otlp_endpoint"),
            ("OTEL_SERVICE_NAME", "telemetry.service_name"),
        ] {
            if let Ok(v) = std::env::var(var) {
                fig = fig.merge(figment::providers::Serialized::default(key, v));
            }
        }
        if let Ok(v) = std::env::var("OTEL_EXPORTER_OTLP_PROTOCOL") {
            // The standard names are `grpc`, `http/protobuf` and `http/json` (not supported).
            let v = if v == "http/protobuf" { "http".to_string() } else { v };
            fig = fig.merge(figment::providers::Serialized::default("telemetry.otlp_protocol", v));
        }
        if let Some(f) = file {
            if !f.exists() {
                return Err(ConfigError::MissingFile(f.to_path_buf()));
            }
            fig = fig.merge(Toml::file(f));
        }
        fig = fig.merge(Env::prefixed("WARDEN__").split("__"));
        let cfg: Config = fig.extract().map_err(|e| {
            // figment names the key path and the source (file or env var) of the bad value.
            ConfigError::Invalid(e.into_iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; "))
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |k: &str, why: &str| Err(ConfigError::Invalid(format!("`{k}`: {why}")));
        if self.datasets.max_upload_bytes == 0 {
            return bad("datasets.max_upload_bytes", "must be > 0");
        }
        if self.datasets.max_concurrent_uploads == 0 {
            return bad("datasets.max_concurrent_uploads", "must be > 0");
        }
        if self.datasets.transitions_topic.is_empty() {
            return bad("datasets.transitions_topic", "must not be empty");
        }
        if self.datasets.default_page_size == 0 || self.datasets.default_page_size > self.datasets.max_page_size {
            return bad("datasets.default_page_size", "must be in 1..=datasets.max_page_size");
        }
        let j = &self.jobs;
        if j.heartbeat_ms == 0 || j.lease_ms < 2 * j.heartbeat_ms {
            return bad(
                "jobs.lease_ms",
                "must be at least twice jobs.heartbeat_ms (and heartbeat_ms > 0)",
            );
        }
        if self.inference.candidate_threads == 0 {
            return bad("inference.candidate_threads", "must be > 0");
        }
        if self.inference.max_concurrent == 0 {
            return bad("inference.max_concurrent", "must be > 0");
        }
        if j.poll_ms == 0 {
            return bad("jobs.poll_ms", "must be > 0");
        }
        if j.keep_checkpoints == 0 {
            return bad("jobs.keep_checkpoints", "must be >= 1 (resuming needs a checkpoint)");
        }
        if j.default_max_attempts == 0 {
            return bad("jobs.default_max_attempts", "must be >= 1");
        }
        if self.storage.data_dir.as_os_str().is_empty() {
            return bad("storage.data_dir", "must not be empty");
        }
        let url = &self.storage.database_url;
        if !url.is_empty()
            && !["sqlite:", "postgres:", "postgresql:"]
                .iter()
                .any(|p| url.starts_with(p))
        {
            return bad("storage.database_url", "must start with `sqlite:` or `postgres://`");
        }
        if tracing_subscriber::EnvFilter::try_new(&self.log.filter).is_err() {
            return bad("log.filter", "not a valid tracing filter (RUST_LOG syntax)");
        }
        let t = &self.telemetry;
        if !(0.0..=1.0).contains(&t.sample_ratio) {
            return bad("telemetry.sample_ratio", "must be between 0 and 1");
        }
        if !(0.0..=1.0).contains(&t.stream_step_ratio) {
            return bad("telemetry.stream_step_ratio", "must be between 0 and 1");
        }
        if t.max_queued_spans == 0 {
            return bad("telemetry.max_queued_spans", "must be > 0");
        }
        if !t.otlp_endpoint.is_empty() && !t.otlp_endpoint.contains("://") {
            return bad(
                "telemetry.otlp_endpoint",
                "must be a URL with its scheme, e.g. http://collector:4317",
            );
        }
        if t.service_name.is_empty() {
            return bad("telemetry.service_name", "must not be empty");
        }
        Ok(())
    }

    /// The database URL in effect (the embedded SQLite file by default).
    pub fn database_url(&self) -> String {
        if self.storage.database_url.is_empty() {
            format!("sqlite://{}", self.storage.data_dir.join("warden.db").display())
        } else {
            self.storage.database_url.clone()
        }
    }
}

#[cfg(test)]
#[allow(clippy::result_large_err)] // figment::Jail's closure signature
mod tests {
    use super::*;

    #[test]
    fn defaults_load_and_env_overrides() {
        figment::Jail::expect_with(|jail| {
            jail.set_env("WARDEN__SERVER__REST_ADDR", "127.0.0.1:9999");
            jail.set_env("WARDEN__AUTH__ENABLED", "false");
            let c = Config::load(None).map_err(|e| e.to_string())?;
            assert_eq!(c.server.rest_addr.port(), 9999);
            assert!(!c.auth.enabled);
            assert_eq!(c.datasets.transitions_topic, "/warden/transitions");
            Ok(())
        });
    }

    #[test]
    fn bad_values_name_the_key() {
        figment::Jail::expect_with(|jail| {
            jail.set_env("WARDEN__SERVER__GRPC_ADDR", "not-an-address");
            let e = Config::load(None).unwrap_err().to_string().to_lowercase();
            assert!(e.contains("grpc_addr"), "{e}");
            Ok(())
        });
        figment::Jail::expect_with(|jail| {
            jail.create_file("w.toml", "[server]\nrest_adr = \"127.0.0.1:1\"\n")?;
            let e = Config::load(Some(Path::new("w.toml"))).unwrap_err().to_string();
            assert!(e.contains("rest_adr"), "{e}");
            Ok(())
        });
    }
}
