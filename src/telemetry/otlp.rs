//! Span export over OTLP (gRPC or HTTP/protobuf): the SDK's batch processor behind a bound
//! that drops and counts spans instead of waiting, and export failures logged at most once a
//! minute. Nothing here can block a request or stop the server.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use opentelemetry::KeyValue;
use opentelemetry::trace::TracerProvider as _;
use opentelemetry_otlp::WithExportConfig;
use opentelemetry_sdk::Resource;
use opentelemetry_sdk::error::OTelSdkResult;
use opentelemetry_sdk::trace::{
    BatchConfigBuilder, BatchSpanProcessor, Sampler, SdkTracer, SdkTracerProvider, Span, SpanData, SpanExporter,
    SpanProcessor,
};

use crate::config::{OtlpProtocol, TelemetryConfig};

/// The OTLP client's own export timeout: a stalled collector holds one batch this long at most.
const EXPORT_TIMEOUT: Duration = Duration::from_secs(5);
/// How often an unreachable collector is reported in the log.
const ERROR_LOG_EVERY: Duration = Duration::from_secs(60);
/// Spans per export request (the SDK's default).
const BATCH: usize = 512;

#[derive(Debug, thiserror::Error)]
pub enum OtlpError {
    #[error("telemetry.otlp_endpoint `{endpoint}`: {reason}")]
    Exporter { endpoint: String, reason: String },
}

/// The tracer provider; `shutdown` flushes what is queued (bounded by the export timeout).
#[derive(Clone)]
pub struct Exporter {
    provider: SdkTracerProvider,
}

impl Exporter {
    pub fn tracer(&self) -> SdkTracer {
        self.provider.tracer("warden")
    }

    /// Exports what is queued now; call from a blocking context.
    pub fn flush(&self) {
        if let Err(e) = self.provider.force_flush() {
            tracing::warn!("OTLP export flush: {e}");
        }
    }

    /// Flushes and stops the export thread; call from a blocking context.
    pub fn shutdown(&self) {
        self.shutdown_within(EXPORT_TIMEOUT * 2);
    }

    /// `shutdown`, waiting at most `limit` for the last export.
    pub fn shutdown_within(&self, limit: Duration) {
        if let Err(e) = self.provider.shutdown_with_timeout(limit) {
            tracing::warn!("OTLP export shutdown: {e}");
        }
    }
}

/// Builds the exporter for `cfg` (which must have an endpoint). Must run inside the Tokio
/// runtime: the gRPC channel's connection task is spawned on it, and the export thread sends
/// its requests through that channel.
pub fn start(cfg: &TelemetryConfig) -> Result<Exporter, OtlpError> {
    let endpoint = cfg.otlp_endpoint.clone();
    let fail = |e: String| OtlpError::Exporter {
        endpoint: endpoint.clone(),
        reason: e,
    };
    let queued = Arc::new(AtomicUsize::new(0));
    let processor = |exporter| Bounded {
        // The SDK's own queue never fills: `Bounded` keeps at most `max_queued_spans` waiting,
        // plus what the export thread holds in its batch.
        inner: BatchSpanProcessor::builder(exporter)
            .with_batch_config(
                BatchConfigBuilder::default()
                    .with_max_queue_size(cfg.max_queued_spans + 2 * BATCH)
                    .with_max_export_batch_size(BATCH)
                    .with_scheduled_delay(Duration::from_secs(1))
                    .build(),
            )
            .build(),
        queued: queued.clone(),
        limit: cfg.max_queued_spans,
    };
    let counted = |inner| Counted {
        inner,
        queued: queued.clone(),
        last_error_log: Mutex::new(None),
    };
    let span_processor = match cfg.otlp_protocol {
        OtlpProtocol::Grpc => {
            let exporter = opentelemetry_otlp::SpanExporter::builder()
                .with_tonic()
                .with_endpoint(endpoint.clone())
                .with_timeout(EXPORT_TIMEOUT)
                .build()
                .map_err(|e| fail(e.to_string()))?;
            processor(counted(exporter))
        }
        OtlpProtocol::Http => {
            let url = http_traces_url(&endpoint);
            // The blocking HTTP client owns a runtime of its own: it is built, used and dropped
            // off the async threads (here, then on the export thread).
            let exporter = std::thread::spawn(move || {
                opentelemetry_otlp::SpanExporter::builder()
                    .with_http()
                    .with_protocol(opentelemetry_otlp::Protocol::HttpBinary)
                    .with_endpoint(url)
                    .with_timeout(EXPORT_TIMEOUT)
                    .build()
                    .map_err(|e| e.to_string())
            })
            .join()
            .map_err(|_| fail("the exporter's builder panicked".into()))?
            .map_err(fail)?;
            processor(counted(exporter))
        }
    };
    let provider = SdkTracerProvider::builder()
        .with_span_processor(span_processor)
        .with_sampler(Sampler::ParentBased(Box::new(Sampler::TraceIdRatioBased(
            cfg.sample_ratio,
        ))))
        .with_resource(resource(cfg))
        .build();
    Ok(Exporter { provider })
}

/// `service.name`, `service.version`, `service.instance.id` and `host.name` (plus
/// `OTEL_RESOURCE_ATTRIBUTES`, which the SDK's detectors read).
fn resource(cfg: &TelemetryConfig) -> Resource {
    let mut attrs = vec![
        KeyValue::new("service.version", env!("CARGO_PKG_VERSION")),
        KeyValue::new("service.instance.id", uuid::Uuid::now_v7().to_string()),
    ];
    if let Some(host) = host_name() {
        attrs.push(KeyValue::new("host.name", host));
    }
    Resource::builder()
        .with_service_name(cfg.service_name.clone())
        .with_attributes(attrs)
        .build()
}

fn host_name() -> Option<String> {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
}

/// The HTTP exporter posts to the URL as given; a bare collector address gets the standard
/// traces path, as the SDKs do for `OTEL_EXPORTER_OTLP_ENDPOINT`.
pub fn http_traces_url(endpoint: &str) -> String {
    let after_scheme = endpoint.split_once("://").map_or(endpoint, |(_, rest)| rest);
    match after_scheme.find('/') {
        Some(i) if after_scheme[i..] != *"/" => endpoint.to_string(),
        _ => format!("{}/v1/traces", endpoint.trim_end_matches('/')),
    }
}

/// Counts what leaves the queue — exported, or dropped because the export failed — and logs
/// failures at most once a minute.
#[derive(Debug)]
struct Counted {
    inner: opentelemetry_otlp::SpanExporter,
    queued: Arc<AtomicUsize>,
    last_error_log: Mutex<Option<Instant>>,
}

impl SpanExporter for Counted {
    async fn export(&self, batch: Vec<SpanData>) -> OTelSdkResult {
        let n = batch.len();
        let result = self.inner.export(batch).await;
        release(&self.queued, n);
        match &result {
            Ok(()) => metrics::counter!("warden_otlp_spans_exported_total").increment(n as u64),
            Err(e) => {
                metrics::counter!("warden_otlp_spans_dropped_total", "reason" => "export_failed").increment(n as u64);
                self.log_failure(n, e);
            }
        }
        result
    }

    fn shutdown_with_timeout(&mut self, timeout: Duration) -> OTelSdkResult {
        self.inner.shutdown_with_timeout(timeout)
    }

    fn force_flush(&mut self) -> OTelSdkResult {
        self.inner.force_flush()
    }

    fn set_resource(&mut self, resource: &Resource) {
        self.inner.set_resource(resource);
    }
}

impl Counted {
    fn log_failure(&self, n: usize, e: &dyn std::fmt::Display) {
        let Ok(mut last) = self.last_error_log.lock() else {
            return;
        };
        if last.is_none_or(|t| t.elapsed() >= ERROR_LOG_EVERY) {
            *last = Some(Instant::now());
            tracing::warn!(
                spans = n,
                "OTLP export failed ({e}); spans are dropped and counted in \
                 warden_otlp_spans_dropped_total, next report in a minute at the earliest"
            );
        }
    }
}

/// `n` spans left the queue (saturating: spans queued before a count reset are not negative).
fn release(queued: &AtomicUsize, n: usize) {
    let _ = queued.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |q| Some(q.saturating_sub(n)));
}

/// The SDK's batch processor behind a bound: a span that would make more than `limit` wait
/// is dropped and counted (`reason="queue_full"`), so a slow collector costs spans, not
/// latency.
#[derive(Debug)]
struct Bounded {
    inner: BatchSpanProcessor,
    queued: Arc<AtomicUsize>,
    limit: usize,
}

impl SpanProcessor for Bounded {
    fn on_start(&self, span: &mut Span, cx: &opentelemetry::Context) {
        self.inner.on_start(span, cx);
    }

    fn on_end(&self, span: SpanData) {
        if self.queued.fetch_add(1, Ordering::Relaxed) >= self.limit {
            release(&self.queued, 1);
            metrics::counter!("warden_otlp_spans_dropped_total", "reason" => "queue_full").increment(1);
            return;
        }
        self.inner.on_end(span);
    }

    fn force_flush(&self) -> OTelSdkResult {
        self.inner.force_flush()
    }

    fn shutdown_with_timeout(&self, timeout: Duration) -> OTelSdkResult {
        self.inner.shutdown_with_timeout(timeout)
    }

    fn set_resource(&mut self, resource: &Resource) {
        self.inner.set_resource(resource);
    }
}

#[cfg(test)]
mod tests {
    use super::http_traces_url;

    #[test]
    fn a_bare_http_endpoint_gets_the_traces_path() {
        assert_eq!(http_traces_url("http://c:4318"), "http://c:4318/v1/traces");
        assert_eq!(http_traces_url("http://c:4318/"), "http://c:4318/v1/traces");
        assert_eq!(http_traces_url("https://c/otlp/v1/traces"), "https://c/otlp/v1/traces");
    }
}
