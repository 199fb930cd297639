//! gRPC API (tonic): the same operations as REST, through the same `Warden` functions.

use std::sync::Arc;

use futures_util::StreamExt;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;
use tracing_opentelemetry::OpenTelemetrySpanExt;

use crate::auth::Scope;
use crate::dataset::{Space, Summary};
use crate::error::ApiError;
use crate::pb;
use crate::pb::dataset_service_server::DatasetService;
use crate::service::{DatasetRecord, Warden};
use crate::telemetry::{RequestTimer, trace_context};

use super::grpc_records::{branch_pb, job_pb, json_value, state_filter};

pub struct DatasetApi {
    pub warden: Arc<Warden>,
}

async fn authorize<T>(w: &Warden, req: &Request<T>, scope: Scope) -> Result<(), Status> {
    w.authorize(auth_header(req).as_deref(), scope).await?;
    Ok(())
}

fn auth_header<T>(req: &Request<T>) -> Option<String> {
    req.metadata()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string)
}

/// The caller's trace context, from the request's metadata.
fn caller<T>(req: &Request<T>) -> Option<opentelemetry::Context> {
    trace_context::remote(req.metadata().as_ref())
}

/// The server span of one RPC (`method` is `Service/Method`): a request id, the semantic
/// convention attributes, and the caller's trace as parent.
fn rpc_span(method: &'static str, caller: Option<opentelemetry::Context>) -> tracing::Span {
    let span = tracing::info_span!(
        "grpc",
        request_id = %uuid::Uuid::now_v7(),
        method,
        otel.name = %format!("warden.v1.{method}"),
        otel.kind = "server",
        otel.status_code = tracing::field::Empty,
        // ActStream: the requests it carried (only some have a span of their own).
        steps = tracing::field::Empty,
        trace_id = tracing::field::Empty,
        span_id = tracing::field::Empty,
    );
    trace_context::adopt(&span, caller);
    trace_context::record_ids(&span);
    let (service, rpc) = method.split_once('/').unwrap_or(("", method));
    span.set_attribute("rpc.system", "grpc");
    span.set_attribute("rpc.service", format!("warden.v1.{service}"));
    span.set_attribute("rpc.method", rpc.to_string());
    span
}

/// Runs one RPC inside a span with a request id (a child of the caller's trace when its
/// metadata carries `traceparent`), recording its count and latency; the reply's metadata
/// names the trace.
async fn observed<T>(
    method: &'static str,
    caller: Option<opentelemetry::Context>,
    fut: impl Future<Output = Result<Response<T>, Status>>,
) -> Result<Response<T>, Status> {
    let span = rpc_span(method, caller);
    let mut timer = RequestTimer::start("grpc", "POST", method);
    let mut res = fut.instrument(span.clone()).await;
    let code = match &res {
        Ok(_) => tonic::Code::Ok,
        Err(s) => s.code(),
    };
    timer.status(format!("{code:?}"));
    span.set_attribute("rpc.grpc.status_code", code as i64);
    if matches!(
        code,
        tonic::Code::Internal | tonic::Code::Unknown | tonic::Code::DataLoss | tonic::Code::Unavailable
    ) {
        span.record("otel.status_code", "error");
    }
    span.in_scope(|| tracing::info!(code = ?code, "rpc done"));
    let metadata = match &mut res {
        Ok(r) => r.metadata_mut(),
        Err(s) => s.metadata_mut(),
    };
    for (k, v) in trace_context::headers_of(&span) {
        if let (Ok(k), Ok(v)) = (
            tonic::metadata::MetadataKey::from_bytes(k.as_bytes()),
            tonic::metadata::MetadataValue::try_from(v.as_str()),
        ) {
            metadata.insert(k, v);
        }
    }
    res
}

fn space_pb(s: &Space) -> pb::Space {
    let kind = match s {
        Space::Box { low, high } => pb::space::Kind::Box(pb::BoxSpace {
            low: low.clone(),
            high: high.clone(),
        }),
        Space::Discrete { n } => pb::space::Kind::Discrete(pb::DiscreteSpace { n: *n }),
    };
    pb::Space { kind: Some(kind) }
}

fn summary_pb(s: &Summary) -> pb::Summary {
    pb::Summary {
        mean: s.mean,
        min: s.min,
        max: s.max,
    }
}

pub fn dataset_pb(r: &DatasetRecord) -> pb::Dataset {
    pb::Dataset {
        id: r.id.clone(),
        name: r.name.clone(),
        sha256: r.sha256.clone(),
        content_hash: r.content_hash.clone(),
        size_bytes: r.size_bytes,
        transitions: r.transitions,
        episodes: r.episodes,
        observation_space: Some(space_pb(&r.observation_space)),
        action_space: Some(space_pb(&r.action_space)),
        episode_return: Some(summary_pb(&r.episode_return)),
        episode_cost: Some(summary_pb(&r.episode_cost)),
        episode_length: Some(summary_pb(&r.episode_length)),
        cost_threshold: r.cost_threshold,
        over_threshold_fraction: r.over_threshold_fraction,
        reward_min: r.reward_min,
        reward_max: r.reward_max,
        reward_range_derived: r.reward_range_derived,
        env: r.env.clone(),
        ignored_topics: r.ignored_topics.keys().cloned().collect(),
        created_at: r.created_at.clone(),
        json: serde_json::to_string(r).unwrap_or_default(),
    }
}

#[tonic::async_trait]
impl DatasetService for DatasetApi {
    async fn upload(&self, req: Request<Streaming<pb::UploadChunk>>) -> Result<Response<pb::UploadReply>, Status> {
        observed("DatasetService/Upload", caller(&req), async {
            authorize(&self.warden, &req, Scope::Write).await?;
            let mut stream = req.into_inner();
            let first = stream
                .message()
                .await?
                .ok_or_else(|| Status::invalid_argument("empty upload stream: the first chunk must carry `name`"))?;
            if first.name.is_empty() {
                return Err(Status::invalid_argument("the first UploadChunk must set `name`"));
            }
            let name = first.name.clone();
            let body = futures_util::stream::once(async move { Ok::<_, ApiError>(bytes::Bytes::from(first.data)) })
                .chain(stream.map(|c| {
                    c.map(|c| bytes::Bytes::from(c.data))
                        .map_err(|s| ApiError::invalid(format!("upload stream: {}", s.message())))
                }));
            let (record, created) = self.warden.upload_dataset(&name, body).await?;
            Ok(Response::new(pb::UploadReply {
                dataset: Some(dataset_pb(&record)),
                created,
            }))
        })
        .await
    }

    async fn get(&self, req: Request<pb::GetDatasetRequest>) -> Result<Response<pb::Dataset>, Status> {
        observed("DatasetService/Get", caller(&req), async {
            authorize(&self.warden, &req, Scope::Read).await?;
            let r = self.warden.get_dataset(&req.get_ref().id).await?;
            Ok(Response::new(dataset_pb(&r)))
        })
        .await
    }

    async fn list(&self, req: Request<pb::ListDatasetsRequest>) -> Result<Response<pb::ListDatasetsReply>, Status> {
        observed("DatasetService/List", caller(&req), async {
            authorize(&self.warden, &req, Scope::Read).await?;
            let r = req.get_ref();
            let limit = (r.limit > 0).then_some(r.limit);
            let (records, next) = self.warden.list_datasets(limit, Some(&r.cursor)).await?;
            Ok(Response::new(pb::ListDatasetsReply {
                datasets: records.iter().map(dataset_pb).collect(),
                next_cursor: next.unwrap_or_default(),
            }))
        })
        .await
    }

    async fn delete(&self, req: Request<pb::DeleteDatasetRequest>) -> Result<Response<pb::DeleteDatasetReply>, Status> {
        observed("DatasetService/Delete", caller(&req), async {
            authorize(&self.warden, &req, Scope::Admin).await?;
            self.warden.delete_dataset(&req.get_ref().id).await?;
            Ok(Response::new(pb::DeleteDatasetReply {}))
        })
        .await
    }
}

pub struct JobApi {
    pub warden: Arc<Warden>,
}

type JobEventStream = std::pin::Pin<Box<dyn futures_util::Stream<Item = Result<pb::JobEvent, Status>> + Send>>;

#[tonic::async_trait]
impl pb::job_service_server::JobService for JobApi {
    async fn submit(&self, req: Request<pb::SubmitJobRequest>) -> Result<Response<pb::Job>, Status> {
        observed("JobService/Submit", caller(&req), async {
            authorize(&self.warden, &req, Scope::Write).await?;
            let r = req.into_inner();
            let config = if r.config_json.trim().is_empty() {
                serde_json::Value::Null
            } else {
                serde_json::from_str(&r.config_json)
                    .map_err(|e| Status::invalid_argument(format!("config_json: {e}")))?
            };
            let sub = crate::service::jobs::JobSubmission {
                algorithm: r.algorithm,
                dataset: r.dataset,
                config,
                seed: r.seed,
                priority: r.priority,
                max_attempts: r.max_attempts,
                idempotency_key: r.idempotency_key,
            };
            let (job, created) = self.warden.submit_job(sub).await?;
            Ok(Response::new(job_pb(&job, created)))
        })
        .await
    }

    async fn get(&self, req: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        observed("JobService/Get", caller(&req), async {
            authorize(&self.warden, &req, Scope::Read).await?;
            Ok(Response::new(job_pb(
                &self.warden.get_job(&req.get_ref().id).await?,
                false,
            )))
        })
        .await
    }

    async fn list(&self, req: Request<pb::ListJobsRequest>) -> Result<Response<pb::ListJobsReply>, Status> {
        observed("JobService/List", caller(&req), async {
            authorize(&self.warden, &req, Scope::Read).await?;
            let r = req.into_inner();
            let nonempty = |s: String| (!s.is_empty()).then_some(s);
            let (jobs, next) = self
                .warden
                .list_jobs(
                    state_filter(r.job_state).map(str::to_string).or(nonempty(r.state)),
                    nonempty(r.algorithm),
                    (r.limit > 0).then_some(r.limit),
                    nonempty(r.cursor),
                )
                .await?;
            Ok(Response::new(pb::ListJobsReply {
                jobs: jobs.iter().map(|j| job_pb(j, false)).collect(),
                next_cursor: next.unwrap_or_default(),
            }))
        })
        .await
    }

    async fn cancel(&self, req: Request<pb::CancelJobRequest>) -> Result<Response<pb::Job>, Status> {
        observed("JobService/Cancel", caller(&req), async {
            authorize(&self.warden, &req, Scope::Write).await?;
            Ok(Response::new(job_pb(
                &self.warden.cancel_job(&req.get_ref().id).await?,
                false,
            )))
        })
        .await
    }

    type WatchJobStream = JobEventStream;

    async fn watch_job(&self, req: Request<pb::WatchJobRequest>) -> Result<Response<Self::WatchJobStream>, Status> {
        use crate::service::jobs::WatchItem;
        observed("JobService/WatchJob", caller(&req), async {
            authorize(&self.warden, &req, Scope::Read).await?;
            let header = auth_header(&req);
            let r = req.into_inner();
            self.warden.get_job(&r.id).await?;
            let events = Box::pin(self.warden.watch_job(r.id, r.after_event)?);
            let guarded = self.warden.while_authorized(header, Scope::Read, events);
            let stream = guarded.map(|item| match item {
                Ok(WatchItem::Event(e)) => Ok(pb::JobEvent {
                    id: e.id,
                    kind: e.kind,
                    data: serde_json::from_str(&e.data).ok().map(|v| json_value(&v)),
                    data_json: e.data,
                    at: e.at,
                    job: None,
                }),
                Ok(WatchItem::End(j)) => Ok(pb::JobEvent {
                    id: 0,
                    kind: "end".into(),
                    data_json: serde_json::to_string(&j).unwrap_or_default(),
                    at: crate::store::now_rfc3339(),
                    data: None,
                    job: Some(job_pb(&j, false)),
                }),
                Err(e) => Err(Status::from(e)),
            });
            Ok(Response::new(Box::pin(stream) as JobEventStream))
        })
        .await
    }
}

pub struct PolicyApi {
    pub warden: Arc<Warden>,
}

fn act_options(o: Option<pb::ActOptions>) -> crate::service::policies::ActRequestOptions {
    let o = o.unwrap_or_default();
    crate::service::policies::ActRequestOptions {
        seed: o.seed,
        candidates: o.candidates,
        gate: o.gate,
        return_candidates: o.return_candidates,
    }
}

fn act_reply(s: &crate::service::policies::Served) -> pb::ActReply {
    let o = &s.output;
    pb::ActReply {
        action: o.action.clone(),
        branch: o.branch.map_or("NONE", |b| b.as_str()).to_string(),
        gate_branch: branch_pb(o.branch).into(),
        v_h_low: o.v_h_low,
        v_h_up: o.v_h_up,
        q_h: o.q_h,
        policy: s.policy.clone(),
        latency_us: s.latency_us,
        seed: o.seed,
        candidates: o
            .candidates
            .as_ref()
            .map(|c| {
                c.iter()
                    .map(|(a, q)| pb::Candidate {
                        action: a.clone(),
                        q_h: *q,
                    })
                    .collect()
            })
            .unwrap_or_default(),
    }
}

type ActStreamOut = std::pin::Pin<Box<dyn futures_util::Stream<Item = Result<pb::ActReply, Status>> + Send>>;

#[tonic::async_trait]
impl pb::policy_service_server::PolicyService for PolicyApi {
    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActReply>, Status> {
        observed("PolicyService/Act", caller(&req), async {
            authorize(&self.warden, &req, Scope::Infer).await?;
            let r = req.into_inner();
            let served = self
                .warden
                .act(&r.policy, r.observation, &act_options(r.options))
                .await?;
            Ok(Response::new(act_reply(&served)))
        })
        .await
    }

    async fn act_batch(&self, req: Request<pb::ActBatchRequest>) -> Result<Response<pb::ActBatchReply>, Status> {
        observed("PolicyService/ActBatch", caller(&req), async {
            authorize(&self.warden, &req, Scope::Infer).await?;
            let r = req.into_inner();
            let policy = self.warden.policy_runtime(&r.policy).await?;
            let obs: Vec<Vec<f32>> = r.observations.into_iter().map(|o| o.values).collect();
            let served = self
                .warden
                .act_with(&r.policy, policy, obs, &act_options(r.options), true)
                .await?;
            Ok(Response::new(pb::ActBatchReply {
                replies: served.iter().map(act_reply).collect(),
            }))
        })
        .await
    }

    type ActStreamStream = ActStreamOut;

    async fn act_stream(
        &self,
        req: Request<Streaming<pb::ActRequest>>,
    ) -> Result<Response<Self::ActStreamStream>, Status> {
        let span = rpc_span("PolicyService/ActStream", caller(&req));
        authorize(&self.warden, &req, Scope::Infer)
            .instrument(span.clone())
            .await?;
        let header = auth_header(&req);
        let replies = stream_replies(self.warden.clone(), req.into_inner(), span);
        Ok(Response::new(Box::pin(self.warden.while_authorized(
            header,
            Scope::Infer,
            replies,
        ))))
    }
}

/// Replies to an episode's requests in order; the policy of the first request is kept for the
/// whole stream, so one episode never switches versions. For a policy whose seed selects a
/// mixture member (BPLC), requests without a seed reuse the first reply's, so the episode
/// follows one member. A stream idle past `inference.stream_idle_timeout_secs`, or past
/// `inference.max_stream_requests` requests, ends with an error saying which.
fn stream_replies(warden: Arc<Warden>, input: Streaming<pb::ActRequest>, span: tracing::Span) -> ActStreamOut {
    struct Episode {
        w: Arc<Warden>,
        input: Streaming<pb::ActRequest>,
        pinned: Option<(Arc<crate::policy::runtime::LoadedPolicy>, Option<u64>)>,
        /// What the stream's first request named (the metrics' label for the whole stream).
        named: String,
        served: u64,
        done: bool,
        span: tracing::Span,
    }
    // Recorded once, when the stream ends however it ends (a field recorded per step would
    // reach the collector as one attribute per step).
    impl Drop for Episode {
        fn drop(&mut self) {
            self.span.record("steps", self.served);
        }
    }
    impl Episode {
        fn end(mut self, e: Status) -> Option<(Result<pb::ActReply, Status>, Self)> {
            self.done = true;
            Some((Err(e), self))
        }
    }
    let start = Episode {
        w: warden,
        input,
        pinned: None,
        named: String::new(),
        served: 0,
        done: false,
        span: span.clone(),
    };
    // Every step runs in the stream's span: a `policy.act` child for the sampled requests.
    let s = futures_util::stream::unfold(start, move |ep: Episode| step(ep).instrument(span.clone()));
    async fn step(mut ep: Episode) -> Option<(Result<pb::ActReply, Status>, Episode)> {
        if ep.done {
            return None;
        }
        let limits = &ep.w.config.inference;
        let idle = std::time::Duration::from_secs(limits.stream_idle_timeout_secs);
        let req = match tokio::time::timeout(idle, ep.input.message()).await {
            Ok(Ok(Some(r))) => r,
            Ok(Ok(None)) => return None,
            Ok(Err(e)) => return ep.end(e),
            Err(_) => {
                let secs = limits.stream_idle_timeout_secs;
                return ep.end(Status::deadline_exceeded(format!(
                    "no request for {secs} s (inference.stream_idle_timeout_secs); the stream is closed"
                )));
            }
        };
        if ep.served >= limits.max_stream_requests {
            let max = limits.max_stream_requests;
            return ep.end(Status::resource_exhausted(format!(
                "the stream has carried {max} requests (inference.max_stream_requests); open a new one"
            )));
        }
        let (policy, sticky) = match ep.pinned.take() {
            Some(p) => p,
            None => match ep.w.policy_runtime(&req.policy).await {
                Ok(p) => {
                    ep.named = req.policy.clone();
                    (p, None)
                }
                Err(e) => return ep.end(Status::from(e)),
            },
        };
        let mut options = act_options(req.options);
        if options.seed.is_none() {
            options.seed = sticky;
        }
        let traced = step_traced(ep.served, ep.w.config.telemetry.stream_step_ratio);
        let res =
            ep.w.act_with(&ep.named, policy.clone(), vec![req.observation], &options, traced)
                .await;
        let sticky = match (&res, sticky) {
            (Ok(v), None) if policy.seed_per_episode() => v.first().map(|s| s.output.seed),
            (_, s) => s,
        };
        ep.served += 1;
        ep.pinned = Some((policy, sticky));
        let item = res.map(|mut v| act_reply(&v.remove(0))).map_err(Status::from);
        Some((item, ep))
    }
    Box::pin(s)
}

/// Whether step `i` (from 0) of a stream gets its own span: the first always, then an even
/// `ratio` share of the steps (0.1: steps 0, 10, 20, …).
fn step_traced(i: u64, ratio: f64) -> bool {
    if ratio <= 0.0 {
        return false;
    }
    i == 0 || (i as f64 * ratio).floor() > ((i - 1) as f64 * ratio).floor()
}

#[cfg(test)]
mod tests {
    use super::step_traced;

    fn traced(n: u64, ratio: f64) -> Vec<u64> {
        (0..n).filter(|&i| step_traced(i, ratio)).collect()
    }

    #[test]
    fn stream_steps_are_sampled_evenly_from_the_first() {
        assert_eq!(traced(25, 0.1), vec![0, 10, 20]);
        assert_eq!(traced(5, 0.5), vec![0, 2, 4]);
        assert_eq!(traced(4, 1.0), vec![0, 1, 2, 3]);
        assert!(traced(100, 0.0).is_empty());
        // A share that does not divide evenly still traces that share of the steps.
        assert_eq!(traced(1000, 0.3).len(), 300);
    }
}
