//! Logging (tracing, pretty or JSON), span export over OTLP, and Prometheus metrics.

pub mod otlp;
pub mod trace_context;

use std::sync::OnceLock;
use std::time::Instant;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::Layer as _;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

use crate::config::{LogConfig, LogFormat, TelemetryConfig};

/// What `init` started; `shutdown` flushes the spans still queued for export.
pub struct Telemetry {
    exporter: Option<otlp::Exporter>,
}

impl Telemetry {
    /// Exports the spans queued so far (the tests wait on it; `shutdown` flushes at exit).
    pub async fn flush(&self) {
        if let Some(e) = self.exporter.clone() {
            let _ = tokio::task::spawn_blocking(move || e.flush()).await;
        }
    }

    /// Flushes queued spans (bounded by the export timeout) off the async threads.
    pub async fn shutdown(self) {
        if let Some(e) = self.exporter {
            let _ = tokio::task::spawn_blocking(move || e.shutdown()).await;
        }
    }
}

/// Installs the global tracing subscriber: logs to stderr (`RUST_LOG` wins over
/// `log.filter`) and, when `telemetry.otlp_endpoint` is set, span export over OTLP. Must run
/// inside the Tokio runtime.
pub fn init(log: &LogConfig, telemetry: &TelemetryConfig) -> Result<Telemetry, otlp::OtlpError> {
    let exporter = if telemetry.otlp_endpoint.is_empty() {
        None
    } else {
        Some(otlp::start(telemetry)?)
    };
    // The log filter applies to the log only: exported spans are every info-level span,
    // whatever the log shows (a `warn` log still exports its requests' traces).
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(&log.filter));
    let otel = exporter.as_ref().map(|e| {
        tracing_opentelemetry::layer()
            .with_tracer(e.tracer())
            .with_filter(tracing_subscriber::filter::LevelFilter::INFO)
    });
    let registry = tracing_subscriber::registry().with(otel);
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr);
    let _ = match log.format {
        LogFormat::Pretty => registry.with(fmt.with_filter(filter)).try_init(),
        LogFormat::Json => registry
            .with(
                fmt.json()
                    .flatten_event(true)
                    .with_current_span(true)
                    .with_filter(filter),
            )
            .try_init(),
    };
    if exporter.is_some() {
        tracing::info!(
            endpoint = %telemetry.otlp_endpoint,
            protocol = ?telemetry.otlp_protocol,
            sample_ratio = telemetry.sample_ratio,
            "exporting spans over OTLP"
        );
    }
    Ok(Telemetry { exporter })
}

/// A trainer process's span export: the runtime its gRPC channel runs on, and the provider
/// to flush before the process exits.
pub struct TrainerTelemetry {
    exporter: Option<(otlp::Exporter, tokio::runtime::Runtime)>,
}

impl TrainerTelemetry {
    /// Makes `span` the child of the worker's attempt span (nothing without export).
    pub fn adopt(&self, span: &tracing::Span, context: &std::collections::HashMap<String, String>) {
        if self.exporter.is_some() {
            trace_context::adopt(span, trace_context::from_map(context));
        }
    }

    /// Exports what the process's spans left queued. Its worker waits for the process to exit
    /// before it finishes the job, so an unreachable collector may hold it 2 s at most.
    pub fn shutdown(self) {
        if let Some((e, rt)) = self.exporter {
            e.shutdown_within(std::time::Duration::from_secs(2));
            rt.shutdown_background();
        }
    }
}

/// A trainer process's logs: plain lines on stderr, which its worker forwards to its own log
/// and quotes (the last lines) when the process dies. With `telemetry` (its worker exports
/// spans), its spans are exported too; an exporter that cannot start is logged, not fatal.
pub fn init_trainer(telemetry: Option<&TelemetryConfig>) -> TrainerTelemetry {
    let mut failed = None;
    let exporter = telemetry.filter(|t| !t.otlp_endpoint.is_empty()).and_then(|t| {
        // The gRPC channel's connection task needs a runtime; one thread, idle but for export.
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| failed = Some(e.to_string()))
            .ok()?;
        let started = {
            let _in = rt.enter();
            otlp::start(t)
        };
        started.map(|e| (e, rt)).map_err(|e| failed = Some(e.to_string())).ok()
    });
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let otel = exporter.as_ref().map(|(e, _)| {
        tracing_opentelemetry::layer()
            .with_tracer(e.tracer())
            .with_filter(tracing_subscriber::filter::LevelFilter::INFO)
    });
    let fmt = tracing_subscriber::fmt::layer()
        .with_ansi(false)
        .without_time()
        .with_target(false)
        .with_writer(std::io::stderr)
        .with_filter(filter);
    let _ = tracing_subscriber::registry().with(otel).with(fmt).try_init();
    if let Some(e) = failed {
        tracing::warn!("trainer process: no span export: {e}");
    }
    TrainerTelemetry { exporter }
}

static PROMETHEUS: OnceLock<PrometheusHandle> = OnceLock::new();

/// The process-wide Prometheus recorder (installed on first use).
pub fn prometheus() -> &'static PrometheusHandle {
    PROMETHEUS.get_or_init(|| {
        let latency = [
            0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
        ];
        // V_h is negative where the state is feasible, up to the cost scale where it is not.
        let safety = [-1.0, -0.5, -0.25, -0.1, 0.0, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0];
        // Phases run for seconds to hours.
        let phases = [1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 1800.0, 3600.0, 7200.0, 21600.0];
        let builder = PrometheusBuilder::new()
            .set_buckets(&latency)
            .and_then(|b| b.set_buckets_for_metric(Matcher::Prefix("warden_act_v_h".into()), &safety))
            .and_then(|b| b.set_buckets_for_metric(Matcher::Full("warden_job_phase_seconds".into()), &phases))
            .unwrap_or_else(|_| PrometheusBuilder::new());
        let recorder = builder.build_recorder();
        let handle = recorder.handle();
        // Another recorder may already be installed (tests); then this handle renders ours only.
        let _ = metrics::set_global_recorder(recorder);
        // Counters an operator alerts on are exported from the start, at 0, not only after
        // their first event (a dashboard would show "no data").
        metrics::counter!("warden_leases_lost_total").increment(0);
        metrics::counter!("warden_dataset_upload_bytes_total").increment(0);
        metrics::gauge!("warden_worker_busy").increment(0.0);
        for reason in ["queue_full", "export_failed"] {
            metrics::counter!("warden_otlp_spans_dropped_total", "reason" => reason).increment(0);
        }
        handle
    })
}

/// Records one request's count and latency when dropped.
pub struct RequestTimer {
    protocol: &'static str,
    /// HTTP method (`GET`, …); gRPC calls are all `POST`.
    method: String,
    route: String,
    start: Instant,
    status: String,
}

impl RequestTimer {
    pub fn start(protocol: &'static str, method: impl Into<String>, route: impl Into<String>) -> Self {
        Self {
            protocol,
            method: method.into(),
            route: route.into(),
            start: Instant::now(),
            status: "ok".into(),
        }
    }

    pub fn status(&mut self, status: impl Into<String>) {
        self.status = status.into();
    }
}

impl Drop for RequestTimer {
    fn drop(&mut self) {
        let labels = [
            ("protocol", self.protocol.to_string()),
            ("method", self.method.clone()),
            ("route", self.route.clone()),
        ];
        metrics::histogram!("warden_request_duration_seconds", &labels).record(self.start.elapsed().as_secs_f64());
        let labels = [
            ("protocol", self.protocol.to_string()),
            ("method", self.method.clone()),
            ("route", self.route.clone()),
            ("status", self.status.clone()),
        ];
        metrics::counter!("warden_requests_total", &labels).increment(1);
    }
}
