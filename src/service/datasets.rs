//! Dataset operations: streamed upload with validation, get, list, delete, load.

use std::collections::BTreeMap;
use std::io::BufReader;

use bytes::Bytes;
use futures_util::{Stream, StreamExt};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use tracing::Instrument;

use super::Warden;
use crate::dataset::{self, Dataset, Space, Summary, columnar, decode::MAGIC};
use crate::error::{ApiError, Code};
use crate::store::{DatasetRow, new_id, now_rfc3339};

/// The dataset record every API returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct DatasetRecord {
    pub id: String,
    pub name: String,
    /// sha256 of the uploaded file.
    pub sha256: String,
    /// Canonical hash of the decoded transitions (docs/dataset-contract.md, "Idempotency").
    pub content_hash: String,
    pub size_bytes: u64,
    pub transitions: u64,
    pub episodes: u64,
    pub observation_space: Space,
    pub action_space: Space,
    pub episode_return: Summary,
    pub episode_cost: Summary,
    pub episode_length: Summary,
    pub cost_threshold: Option<f64>,
    pub over_threshold_fraction: Option<f64>,
    pub reward_min: f64,
    pub reward_max: f64,
    pub reward_range_derived: bool,
    pub env: Option<String>,
    /// Other topics in the file and their message counts (ignored).
    pub ignored_topics: BTreeMap<String, u64>,
    pub created_at: String,
}

/// Statistics of a decoded file, before it has an id (what `warden dataset inspect` prints).
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    pub content_hash: String,
    pub transitions: u64,
    pub episodes: u64,
    pub observation_space: Space,
    pub action_space: Space,
    pub episode_return: Summary,
    pub episode_cost: Summary,
    pub episode_length: Summary,
    pub cost_threshold: Option<f64>,
    pub over_threshold_fraction: Option<f64>,
    pub reward_min: f64,
    pub reward_max: f64,
    pub reward_range_derived: bool,
    pub env: Option<String>,
    pub ignored_topics: BTreeMap<String, u64>,
}

impl Inspection {
    pub fn of(d: &dataset::Decoded) -> Self {
        let ds = &d.dataset;
        let s = ds.stats();
        Inspection {
            content_hash: ds.content_hash(),
            transitions: s.transitions,
            episodes: s.episodes,
            observation_space: ds.observation_space.clone(),
            action_space: ds.action_space.clone(),
            episode_return: s.episode_return,
            episode_cost: s.episode_cost,
            episode_length: s.episode_length,
            cost_threshold: ds.metadata.cost_threshold,
            over_threshold_fraction: s.over_threshold_fraction,
            reward_min: ds.metadata.reward_min,
            reward_max: ds.metadata.reward_max,
            reward_range_derived: ds.metadata.reward_range_derived,
            env: ds.metadata.env.clone(),
            ignored_topics: d.ignored_topics.clone(),
        }
    }
}

/// Decodes a local file (blocking): what `warden dataset inspect` and the upload path share.
pub fn inspect_file(
    path: &std::path::Path,
    topic: &str,
    limits: &dataset::Limits,
) -> Result<dataset::Decoded, dataset::DecodeError> {
    let f = std::fs::File::open(path)?;
    dataset::decode_within(BufReader::with_capacity(1 << 20, f), topic, limits)
}

impl DatasetRecord {
    /// What a job's memory estimate needs to know of the dataset.
    pub fn shape(&self) -> crate::algo::memory::Shape {
        crate::algo::memory::Shape {
            transitions: self.transitions,
            observation_space: self.observation_space.clone(),
            action_space: self.action_space.clone(),
        }
    }
}

/// An upload on disk: the scratch file, its SHA-256 and size.
struct Received {
    tmp: tempfile::NamedTempFile,
    sha256: String,
    size: u64,
}

impl DatasetRecord {
    /// A new record for an upload and what its decoding found.
    fn new(id: String, name: &str, received: &Received, inspection: Inspection) -> Self {
        DatasetRecord {
            id,
            name: name.to_string(),
            sha256: received.sha256.clone(),
            content_hash: inspection.content_hash,
            size_bytes: received.size,
            transitions: inspection.transitions,
            episodes: inspection.episodes,
            observation_space: inspection.observation_space,
            action_space: inspection.action_space,
            episode_return: inspection.episode_return,
            episode_cost: inspection.episode_cost,
            episode_length: inspection.episode_length,
            cost_threshold: inspection.cost_threshold,
            over_threshold_fraction: inspection.over_threshold_fraction,
            reward_min: inspection.reward_min,
            reward_max: inspection.reward_max,
            reward_range_derived: inspection.reward_range_derived,
            env: inspection.env,
            ignored_topics: inspection.ignored_topics,
            created_at: now_rfc3339(),
        }
    }
}

fn record_of(row: &DatasetRow) -> Result<DatasetRecord, ApiError> {
    serde_json::from_str(&row.record)
        .map_err(|e| ApiError::internal(format!("stored record of {} is unreadable: {e}", row.id)))
}

/// Checks a dataset name: what users see in listings, so keep it printable.
/// What a file declares about its transitions (besides the spaces, which the content hash
/// covers): uploads of the same transitions must agree on it to share a record.
#[derive(PartialEq)]
struct DeclaredMeta {
    cost_threshold: Option<f64>,
    reward_range: Option<(f64, f64)>,
    env: Option<String>,
}

impl DeclaredMeta {
    fn of(r: &DatasetRecord) -> Self {
        Self {
            cost_threshold: r.cost_threshold,
            reward_range: (!r.reward_range_derived).then_some((r.reward_min, r.reward_max)),
            env: r.env.clone(),
        }
    }
}

/// The existing record for the same transitions, if the upload declared the same metadata;
/// otherwise 409 naming the keys that differ (returning the other record would hand this
/// uploader someone else's `cost_threshold` or reward range without a word).
fn same_metadata(existing: DatasetRecord, new: &DatasetRecord) -> Result<DatasetRecord, ApiError> {
    let (a, b) = (DeclaredMeta::of(&existing), DeclaredMeta::of(new));
    let mut differ = Vec::new();
    if a.cost_threshold != b.cost_threshold {
        differ.push("cost_threshold");
    }
    if a.reward_range != b.reward_range {
        differ.push("reward_min/reward_max");
    }
    if a.env != b.env {
        differ.push("env");
    }
    if differ.is_empty() {
        return Ok(existing);
    }
    Err(ApiError::new(
        Code::Conflict,
        format!(
            "dataset `{}` holds the same transitions with different metadata ({}); upload with the same metadata to reuse it",
            existing.id,
            differ.join(", ")
        ),
    ))
}

fn check_name(name: &str) -> Result<(), ApiError> {
    if name.trim().is_empty() || name.len() > 200 || name.chars().any(char::is_control) {
        return Err(ApiError::invalid("`name` must be 1-200 printable characters"));
    }
    Ok(())
}

impl Warden {
    /// Streams an upload to a scratch file (hashing as it goes, refusing oversize bodies and
    /// non-MCAP data early), decodes and validates it on a blocking thread, and stores it.
    /// Returns the record and whether it was newly created (false: same content existed).
    pub async fn upload_dataset<S, E>(&self, name: &str, body: S) -> Result<(DatasetRecord, bool), ApiError>
    where
        S: Stream<Item = Result<Bytes, E>>,
        E: Into<ApiError>,
    {
        let span = tracing::info_span!(
            "dataset.upload",
            name = %name,
            bytes = tracing::field::Empty,
            transitions = tracing::field::Empty,
            dataset_id = tracing::field::Empty,
        );
        self.receive_dataset(name, body).instrument(span).await
    }

    /// `upload_dataset` inside its span: receive (to a temporary file), decode and validate,
    /// store — each a child span.
    async fn receive_dataset<S, E>(&self, name: &str, body: S) -> Result<(DatasetRecord, bool), ApiError>
    where
        S: Stream<Item = Result<Bytes, E>>,
        E: Into<ApiError>,
    {
        check_name(name)?;
        let _slot = self.upload_slots.clone().try_acquire_owned().map_err(|_| {
            ApiError::new(
                Code::ResourceExhausted,
                format!(
                    "too many uploads in progress (datasets.max_concurrent_uploads = {}); retry later",
                    self.config.datasets.max_concurrent_uploads
                ),
            )
        })?;
        let received = self.receive_to_file(body).await?;
        tracing::Span::current().record("bytes", received.size);
        let (decoded, inspection) = self.decode_upload(&received.tmp).await?;
        tracing::Span::current().record("transitions", inspection.transitions);
        let record = DatasetRecord::new(new_id("ds_"), name, &received, inspection);
        if let Some(existing) = self.db.dataset_by_content(&record.content_hash).await? {
            let existing = same_metadata(record_of(&existing)?, &record)?;
            tracing::info!(dataset_id = %existing.id, "upload matches an existing dataset");
            return Ok((existing, false));
        }
        self.store_new(record, received, decoded.dataset).await
    }

    /// The body into a scratch file, hashed as it arrives; refused as soon as it exceeds
    /// `datasets.max_upload_bytes` or its first bytes are not MCAP's magic.
    async fn receive_to_file<S, E>(&self, body: S) -> Result<Received, ApiError>
    where
        S: Stream<Item = Result<Bytes, E>>,
        E: Into<ApiError>,
    {
        let limit = self.config.datasets.max_upload_bytes;
        let tmp = self.blobs.upload_file()?;
        let std_file = tmp
            .as_file()
            .try_clone()
            .map_err(|e| ApiError::internal(e.to_string()))?;
        let mut file = tokio::io::BufWriter::with_capacity(1 << 20, tokio::fs::File::from_std(std_file));
        let mut hasher = Sha256::new();
        let mut size: u64 = 0;
        let mut head: Vec<u8> = Vec::with_capacity(MAGIC.len());
        let mut body = std::pin::pin!(body);
        let receiving = tracing::info_span!("dataset.receive");
        while let Some(chunk) = body.next().instrument(receiving.clone()).await {
            let chunk = chunk.map_err(Into::into)?;
            size += chunk.len() as u64;
            if size > limit {
                return Err(ApiError::new(
                    Code::PayloadTooLarge,
                    format!("upload exceeds the limit of {limit} bytes (datasets.max_upload_bytes)"),
                ));
            }
            if head.len() < MAGIC.len() {
                let take = (MAGIC.len() - head.len()).min(chunk.len());
                head.extend_from_slice(&chunk[..take]);
                if head[..] != MAGIC[..head.len()] {
                    return Err(dataset::DecodeError::NotMcap.into());
                }
            }
            hasher.update(&chunk);
            metrics::counter!("warden_dataset_upload_bytes_total").increment(chunk.len() as u64);
            file.write_all(&chunk)
                .instrument(receiving.clone())
                .await
                .map_err(|e| ApiError::internal(format!("writing upload: {e}")))?;
        }
        if head.len() < MAGIC.len() {
            return Err(dataset::DecodeError::NotMcap.into());
        }
        file.flush().await.map_err(|e| ApiError::internal(e.to_string()))?;
        file.get_ref()
            .sync_all()
            .await
            .map_err(|e| ApiError::internal(e.to_string()))?;
        Ok(Received {
            tmp,
            sha256: hex::encode(hasher.finalize()),
            size,
        })
    }

    /// Decoding, hashing and the statistics are CPU work over every column: on a blocking
    /// thread, off the async runtime.
    async fn decode_upload(&self, tmp: &tempfile::NamedTempFile) -> Result<(dataset::Decoded, Inspection), ApiError> {
        let topic = self.config.datasets.transitions_topic.clone();
        let limits = self.config.datasets.decode_limits();
        let path = tmp.path().to_path_buf();
        let decoding = tracing::info_span!("dataset.decode");
        tokio::task::spawn_blocking(move || {
            decoding.in_scope(|| {
                let decoded = inspect_file(&path, &topic, &limits)?;
                let inspection = Inspection::of(&decoded);
                Ok::<_, ApiError>((decoded, inspection))
            })
        })
        .await
        .map_err(|e| ApiError::internal(format!("decoder task failed: {e}")))?
    }

    /// Writes the columns and then the row; a concurrent upload of the same content that won
    /// the race keeps its record (ours is removed), and a failed insert leaves no columns.
    async fn store_new(
        &self,
        record: DatasetRecord,
        received: Received,
        dataset: Dataset,
    ) -> Result<(DatasetRecord, bool), ApiError> {
        let id = record.id.clone();
        let row = DatasetRow {
            id: id.clone(),
            name: record.name.clone(),
            sha256: record.sha256.clone(),
            content_hash: record.content_hash.clone(),
            size_bytes: record.size_bytes,
            transitions: record.transitions,
            episodes: record.episodes,
            record: serde_json::to_string(&record).map_err(|e| ApiError::internal(e.to_string()))?,
            created_at: record.created_at.clone(),
        };
        let blobs = self.blobs.clone();
        let commit_id = id.clone();
        let tmp_path = received.tmp.into_temp_path();
        // The columns are written from the decoded dataset itself (no serialized copy in memory).
        let storing = tracing::info_span!("dataset.store", dataset_id = %id);
        let written = storing.clone();
        tokio::task::spawn_blocking(move || {
            written.in_scope(|| blobs.commit_dataset(&commit_id, tmp_path, |p| columnar::write_file(&dataset, p)))
        })
        .await
        .map_err(|e| ApiError::internal(format!("storing task failed: {e}")))??;
        tracing::Span::current().record("dataset_id", id.as_str());
        match self.db.insert_dataset(&row).instrument(storing).await {
            Ok(true) => {
                tracing::info!(dataset_id = %id, transitions = record.transitions, "dataset stored");
                Ok((record, true))
            }
            Ok(false) => {
                let blobs = self.blobs.clone();
                let dup = id.clone();
                tokio::task::spawn_blocking(move || blobs.remove_dataset(&dup))
                    .await
                    .map_err(|e| ApiError::internal(e.to_string()))??;
                let existing = self
                    .db
                    .dataset_by_content(&record.content_hash)
                    .await?
                    .ok_or_else(|| ApiError::internal("dataset vanished after a duplicate insert"))?;
                Ok((same_metadata(record_of(&existing)?, &record)?, false))
            }
            Err(e) => {
                let _ = self.blobs.remove_dataset(&id);
                Err(e.into())
            }
        }
    }

    pub async fn get_dataset(&self, id: &str) -> Result<DatasetRecord, ApiError> {
        let row = self
            .db
            .dataset(id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no dataset with id `{id}`")))?;
        record_of(&row)
    }

    /// One page of datasets and the cursor of the next page (None on the last).
    pub async fn list_datasets(
        &self,
        limit: Option<u32>,
        cursor: Option<&str>,
    ) -> Result<(Vec<DatasetRecord>, Option<String>), ApiError> {
        let limit = self.page_size(limit);
        let rows = self.db.datasets(cursor.filter(|c| !c.is_empty()), limit + 1).await?;
        let more = rows.len() > limit as usize;
        let records = rows
            .iter()
            .take(limit as usize)
            .map(record_of)
            .collect::<Result<Vec<_>, _>>()?;
        let next = if more {
            records.last().map(|r| r.id.clone())
        } else {
            None
        };
        Ok((records, next))
    }

    /// Deletes a dataset: the row first (so no reader finds a row without files), then files.
    /// Refusing datasets that jobs still reference (409) comes with the job queue, which
    /// owns those references.
    pub async fn delete_dataset(&self, id: &str) -> Result<(), ApiError> {
        if !self.db.delete_dataset(id).await? {
            return Err(ApiError::not_found(format!("no dataset with id `{id}`")));
        }
        let blobs = self.blobs.clone();
        let id2 = id.to_string();
        tokio::task::spawn_blocking(move || blobs.remove_dataset(&id2))
            .await
            .map_err(|e| ApiError::internal(e.to_string()))??;
        tracing::info!(dataset_id = %id, "dataset deleted");
        Ok(())
    }

    /// Loads a stored dataset into memory (blocking work on a blocking thread).
    pub async fn load_dataset(&self, id: &str) -> Result<Dataset, ApiError> {
        self.get_dataset(id).await?;
        let path = self.blobs.columns_path(id);
        tokio::task::spawn_blocking(move || columnar::load(&path))
            .await
            .map_err(|e| ApiError::internal(e.to_string()))?
            .map_err(|e| ApiError::internal(e.to_string()))
    }
}
