//! The database: SQLite (embedded default) through sqlx, migrated on open.

use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, SqlitePool as Pool};

use super::StoreError;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/sqlite");

#[derive(Clone)]
pub struct Db {
    pool: Pool,
}

#[derive(Debug, Clone)]
pub struct DatasetRow {
    pub id: String,
    pub name: String,
    pub sha256: String,
    pub content_hash: String,
    pub size_bytes: u64,
    pub transitions: u64,
    pub episodes: u64,
    pub record: String,
    pub created_at: String,
}

#[derive(Debug, Clone)]
pub struct TokenRow {
    pub id: String,
    pub name: String,
    pub scopes: String,
    pub created_at: String,
    pub revoked_at: Option<String>,
}

fn dataset_row(r: &sqlx::sqlite::SqliteRow) -> Result<DatasetRow, sqlx::Error> {
    Ok(DatasetRow {
        id: r.try_get("id")?,
        name: r.try_get("name")?,
        sha256: r.try_get("sha256")?,
        content_hash: r.try_get("content_hash")?,
        size_bytes: r.try_get::<i64, _>("size_bytes")? as u64,
        transitions: r.try_get::<i64, _>("transitions")? as u64,
        episodes: r.try_get::<i64, _>("episodes")? as u64,
        record: r.try_get("record")?,
        created_at: r.try_get("created_at")?,
    })
}

fn token_row(r: &sqlx::sqlite::SqliteRow) -> Result<TokenRow, sqlx::Error> {
    Ok(TokenRow {
        id: r.try_get("id")?,
        name: r.try_get("name")?,
        scopes: r.try_get("scopes")?,
        created_at: r.try_get("created_at")?,
        revoked_at: r.try_get("revoked_at")?,
    })
}

fn is_unique_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(d) if d.is_unique_violation())
}

macro_rules! select_datasets {
    ($rest:literal) => {
        concat!("SELECT id, name, sha256, content_hash, size_bytes, transitions, episodes, record, created_at FROM datasets ", $rest)
    };
}

impl Db {
    /// Opens (creating if needed) and migrates the database.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let pool: SqlitePool = SqlitePoolOptions::new().max_connections(8).connect_with(opts).await?;
        MIGRATOR.run(&pool).await?;
        Ok(Self { pool })
    }

    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    /// Inserts a dataset; `Ok(false)` when a dataset with the same content hash exists.
    pub async fn insert_dataset(&self, d: &DatasetRow) -> Result<bool, StoreError> {
        let res = sqlx::query(
            "INSERT INTO datasets (id, name, sha256, content_hash, size_bytes, transitions, episodes, record, created_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
        let row = sqlx::query(select_datasets!("WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.as_ref().map(dataset_row).transpose()?)
    }

    pub async fn dataset_by_content(&self, content_hash: &str) -> Result<Option<DatasetRow>, StoreError> {
        let row = sqlx::query(select_datasets!("WHERE content_hash = ?"))
            .bind(content_hash)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.as_ref().map(dataset_row).transpose()?)
    }

    /// One page of datasets in creation order, after `cursor` (an id).
    pub async fn datasets(&self, cursor: Option<&str>, limit: u32) -> Result<Vec<DatasetRow>, StoreError> {
        let rows = sqlx::query(select_datasets!("WHERE id > ? ORDER BY id LIMIT ?"))
            .bind(cursor.unwrap_or(""))
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.iter().map(dataset_row).collect::<Result<_, _>>()?)
    }

    pub async fn dataset_ids(&self) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar("SELECT id FROM datasets")
            .fetch_all(&self.pool)
            .await?)
    }

    /// Deletes a dataset row; `Ok(false)` when there was none.
    pub async fn delete_dataset(&self, id: &str) -> Result<bool, StoreError> {
        let res = sqlx::query("DELETE FROM datasets WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(res.rows_affected() > 0)
    }

    pub async fn count_tokens(&self) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM tokens")
            .fetch_one(&self.pool)
            .await?)
    }

    pub async fn insert_token(&self, t: &TokenRow, secret_hash: &str) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO tokens (id, name, scopes, secret_hash, created_at) VALUES (?, ?, ?, ?, ?)")
            .bind(&t.id)
            .bind(&t.name)
            .bind(&t.scopes)
            .bind(secret_hash)
            .bind(&t.created_at)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The live (not revoked) token with this secret hash.
    pub async fn token_by_hash(&self, secret_hash: &str) -> Result<Option<TokenRow>, StoreError> {
        let row = sqlx::query(
            "SELECT id, name, scopes, created_at, revoked_at FROM tokens WHERE secret_hash = ? AND revoked_at IS NULL",
        )
        .bind(secret_hash)
        .fetch_optional(&self.pool)
        .await?;
        Ok(row.as_ref().map(token_row).transpose()?)
    }

    pub async fn tokens(&self) -> Result<Vec<TokenRow>, StoreError> {
        let rows = sqlx::query("SELECT id, name, scopes, created_at, revoked_at FROM tokens ORDER BY id")
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.iter().map(token_row).collect::<Result<_, _>>()?)
    }

    /// Revokes a token; `Ok(false)` when no live token has this id.
    pub async fn revoke_token(&self, id: &str, at: &str) -> Result<bool, StoreError> {
        let res = sqlx::query("UPDATE tokens SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL")
            .bind(at)
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(res.rows_affected() > 0)
    }
}
