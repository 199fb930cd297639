//! gRPC API (tonic): the same operations as REST, through the same `Warden` functions.

use std::sync::Arc;

use futures_util::StreamExt;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::auth::Scope;
use crate::dataset::{Space, Summary};
use crate::error::ApiError;
use crate::pb;
use crate::pb::dataset_service_server::DatasetService;
use crate::service::{DatasetRecord, Warden};
use crate::telemetry::RequestTimer;

pub struct DatasetApi {
    pub warden: Arc<Warden>,
}

async fn authorize<T>(w: &Warden, req: &Request<T>, scope: Scope) -> Result<(), Status> {
    let h = req.metadata().get("authorization").and_then(|v| v.to_str().ok());
    w.authorize(h, scope).await?;
    Ok(())
}

/// Runs one RPC inside a span with a request id, recording its count and latency.
async fn observed<T>(method: &'static str, fut: impl Future<Output = Result<T, Status>>) -> Result<T, Status> {
    let request_id = uuid::Uuid::now_v7().to_string();
    let span = tracing::info_span!("grpc", request_id = %request_id, method);
    let mut timer = RequestTimer::start("grpc", method);
    let res = fut.instrument(span.clone()).await;
    let code = match &res {
        Ok(_) => tonic::Code::Ok,
        Err(s) => s.code(),
    };
    timer.status(format!("{code:?}"));
    span.in_scope(|| tracing::info!(code = ?code, "rpc done"));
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
        observed("DatasetService/Upload", async {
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
        observed("DatasetService/Get", async {
            authorize(&self.warden, &req, Scope::Read).await?;
            let r = self.warden.get_dataset(&req.get_ref().id).await?;
            Ok(Response::new(dataset_pb(&r)))
        })
        .await
    }

    async fn list(&self, req: Request<pb::ListDatasetsRequest>) -> Result<Response<pb::ListDatasetsReply>, Status> {
        observed("DatasetService/List", async {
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
        observed("DatasetService/Delete", async {
            authorize(&self.warden, &req, Scope::Admin).await?;
            self.warden.delete_dataset(&req.get_ref().id).await?;
            Ok(Response::new(pb::DeleteDatasetReply {}))
        })
        .await
    }
}
