//! Persistence: the database (`db`) and the data directory (`blobs`). The only module that
//! speaks SQL or touches files under the data directory.

pub mod blobs;
pub mod db;

pub use blobs::Blobs;
pub use db::{
    Backend, CheckpointRow, Claim, DatasetRow, Db, EventRow, JobFilter, JobRow, MetricRow, PolicyRow, TokenRow,
};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("data directory: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Columnar(#[from] crate::dataset::columnar::ColumnarError),
}

/// Current time as RFC 3339 (UTC, milliseconds).
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}

/// A new time-ordered id with a type prefix (`ds_`, `tok_`, …); ordering by id is ordering by
/// creation time, which keyset pagination relies on.
pub fn new_id(prefix: &str) -> String {
    format!("{prefix}{}", uuid::Uuid::now_v7().simple())
}
