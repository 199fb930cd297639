//! W3C trace context (`traceparent` / `tracestate`) on the way in and out: a request's span
//! becomes the child of its caller's, replies name the trace, and Warden's own REST client
//! continues the caller's trace.

use std::collections::HashMap;

use axum::http;
use opentelemetry::propagation::{Extractor, TextMapPropagator};
use opentelemetry::trace::TraceContextExt;
use opentelemetry_http::{HeaderExtractor, HeaderInjector};
use opentelemetry_sdk::propagation::TraceContextPropagator;
use tracing_opentelemetry::OpenTelemetrySpanExt;

/// The caller's trace context in `headers`, if they carry a valid one.
pub fn remote(headers: &http::HeaderMap) -> Option<opentelemetry::Context> {
    extract(&HeaderExtractor(headers))
}

/// The trace context carried by a `traceparent` / `tracestate` map, if valid.
pub fn from_map(carrier: &HashMap<String, String>) -> Option<opentelemetry::Context> {
    extract(carrier)
}

fn extract(carrier: &dyn Extractor) -> Option<opentelemetry::Context> {
    let cx = TraceContextPropagator::new().extract(carrier);
    cx.span().span_context().is_valid().then_some(cx)
}

/// Makes `span` the child of the caller's trace context, if any. Call before the span is
/// first entered.
pub fn adopt(span: &tracing::Span, remote: Option<opentelemetry::Context>) {
    if let Some(cx) = remote {
        // Fails only without an OpenTelemetry layer (export off), where there is nothing to join.
        let _ = span.set_parent(cx);
    }
}

/// The `traceparent` (and `tracestate`) of `span`, as headers; empty when the span is not
/// traced (export off).
pub fn headers_of(span: &tracing::Span) -> HashMap<String, String> {
    let cx = span.context();
    let mut out = HashMap::new();
    if cx.span().span_context().is_valid() {
        TraceContextPropagator::new().inject_context(&cx, &mut out);
    }
    out
}

/// Writes `span`'s trace context into `headers` (replies, and the CLI's outgoing requests).
pub fn inject(span: &tracing::Span, headers: &mut http::HeaderMap) {
    let cx = span.context();
    if cx.span().span_context().is_valid() {
        TraceContextPropagator::new().inject_context(&cx, &mut HeaderInjector(headers));
    }
}

/// Links `span` to the span named by a stored `traceparent` (a job's attempt to the request
/// that submitted it, which ended long before).
pub fn link(span: &tracing::Span, traceparent: &str) {
    let carrier = HashMap::from([("traceparent".to_string(), traceparent.to_string())]);
    if let Some(cx) = extract(&carrier) {
        span.add_link(cx.span().span_context().clone());
    }
}

/// Records the span's trace and span ids in its `trace_id` / `span_id` fields (declared
/// empty), so the log lines inside it name the trace they belong to. Nothing without export.
pub fn record_ids(span: &tracing::Span) {
    let cx = span.context();
    let sc = cx.span().span_context().clone();
    if sc.is_valid() {
        span.record("trace_id", sc.trace_id().to_string());
        span.record("span_id", sc.span_id().to_string());
    }
}
