use sqlx::Row;

use super::{Db, is_unique_violation};
use crate::store::StoreError;

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct DatasetRow {
    pub id: String,
    pub name: String,
    pub sha256: String,
    pub content_hash: String,
    #[sqlx(try_from = "i64")]
    pub size_bytes: u64,
    #[sqlx(try_from = "i64")]
    pub transitions: u64,
    #[sqlx(try_from = "i64")]
    pub episodes: u64,
    pub record: String,
    pub created_at: String,
}

macro_rules! select_datasets {
    ($rest:literal) => {
        concat!(
            "SELECT id, name, sha256, content_hash, size_bytes, transitions, episodes, record, created_at FROM datasets ",
            $rest
        )
    };
}

impl Db {
    /// Inserts a dataset; `Ok(false)` when a dataset with the same content hash exists.
    pub async fn insert_dataset(&self, d: &DatasetRow) -> Result<bool, StoreError> {
        let res = sqlx::query(
            "INSERT INTO datasets (id, name, sha256, content_hash, size_bytes, transitions, episodes, record, created_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
        )
        .bind(&d.id)
        .bind(&d.name)
        .bind(&d.sha256)
        .bind(&d.content_hash)
        .bind(d.size_bytes as i64)
        .bind(d.transitions as i64)
        .bind(d.episodes as i64)
        .bind(&d.record)
        .bind(&d.created_at)
        .execute(&self.pool)
        .await;
        match res {
            Ok(_) => Ok(true),
            Err(e) if is_unique_violation(&e) => Ok(false),
            Err(e) => Err(e.into()),
        }
    }

    pub async fn dataset(&self, id: &str) -> Result<Option<DatasetRow>, StoreError> {
        let r = sqlx::query_as::<_, DatasetRow>(select_datasets!("WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r)
    }

    pub async fn dataset_by_content(&self, content_hash: &str) -> Result<Option<DatasetRow>, StoreError> {
        let r = sqlx::query_as::<_, DatasetRow>(select_datasets!("WHERE content_hash = $1"))
            .bind(content_hash)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r)
    }

    /// One page of datasets in creation order, after `cursor` (an id).
    pub async fn datasets(&self, cursor: Option<&str>, limit: u32) -> Result<Vec<DatasetRow>, StoreError> {
        let rows = sqlx::query_as::<_, DatasetRow>(select_datasets!("WHERE id > $1 ORDER BY id LIMIT $2"))
            .bind(cursor.unwrap_or(""))
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        Ok(rows)
    }

    pub async fn dataset_ids(&self) -> Result<Vec<String>, StoreError> {
        let rows = sqlx::query("SELECT id FROM datasets").fetch_all(&self.pool).await?;
        Ok(rows
            .iter()
            .map(|r| r.try_get::<String, _>("id"))
            .collect::<Result<_, _>>()?)
    }

    /// Deletes a dataset row unless a queued or running job references it. `Ok(false)` when
    /// there was no such dataset; `Conflict` names a referencing job.
    pub async fn delete_dataset(&self, id: &str) -> Result<bool, StoreError> {
        // One guarded write statement, not a read-then-write transaction: on SQLite (WAL) a
        // deferred transaction that read before another connection's commit cannot upgrade to a
        // writer (SQLITE_BUSY at once, which the busy timeout does not cover).
        let res = sqlx::query(
            "DELETE FROM datasets WHERE id = $1 AND NOT EXISTS \
             (SELECT 1 FROM jobs WHERE dataset_id = $1 AND state IN ('queued', 'running'))",
        )
        .bind(id)
        .execute(&self.pool)
        .await?;
        if res.rows_affected() > 0 {
            return Ok(true);
        }
        // Nothing deleted: either there is no such dataset or an active job holds it.
        let active =
            sqlx::query("SELECT id FROM jobs WHERE dataset_id = $1 AND state IN ('queued', 'running') LIMIT 1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?;
        if let Some(j) = active {
            let job: String = j.try_get("id")?;
            return Err(StoreError::Conflict(format!(
                "dataset `{id}` is used by job `{job}`, which is queued or running; cancel it or wait for it to finish"
            )));
        }
        Ok(false)
    }
}
