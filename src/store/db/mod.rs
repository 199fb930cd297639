//! The database through sqlx's `Any` driver: SQLite (embedded default) or PostgreSQL
//! (`postgres://…`, for several workers and hosts). Queries use `$N` placeholders, which both
//! accept; the few statements whose SQL differs (the job claim) branch on [`Backend`].

mod aliases;
mod datasets;
mod jobs;
mod tokens;

use std::sync::Arc;
use std::time::Duration;

use sqlx::any::{AnyPoolOptions, install_default_drivers};
use sqlx::{AnyPool, Executor};

pub use aliases::AliasMove;
pub use datasets::DatasetRow;
pub use jobs::{CheckpointRow, Claim, EventRow, JobFilter, JobRow, MetricRow, PolicyRow};
pub use tokens::TokenRow;

use super::StoreError;

static SQLITE: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/sqlite");
static POSTGRES: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/postgres");

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

#[derive(Clone)]
pub struct Db {
    pool: AnyPool,
    backend: Backend,
    /// Counts job events committed (by this process, and on PostgreSQL by any process, through
    /// `LISTEN`): watchers wait on it instead of polling.
    events: Arc<tokio::sync::watch::Sender<u64>>,
}

/// The PostgreSQL channel job-event commits are announced on.
const EVENTS_CHANNEL: &str = "warden_job_events";

pub(crate) fn is_unique_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(d) if d.is_unique_violation())
}

impl Db {
    /// Opens (creating if needed) and migrates the database at `url`.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        install_default_drivers();
        let (backend, url) = if url.starts_with("postgres:") || url.starts_with("postgresql:") {
            (Backend::Postgres, url.to_string())
        } else {
            // Create the file on first start.
            let sep = if url.contains('?') { '&' } else { '?' };
            let url = if url.contains("mode=") {
                url.to_string()
            } else {
                format!("{url}{sep}mode=rwc")
            };
            (Backend::Sqlite, url)
        };
        let pool = AnyPoolOptions::new()
            .max_connections(if backend == Backend::Sqlite { 8 } else { 16 })
            .acquire_timeout(Duration::from_secs(30))
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    if backend == Backend::Sqlite {
                        // WAL lets readers run beside the writer; FULL sync makes commits durable.
                        conn.execute("PRAGMA journal_mode = WAL").await?;
                        conn.execute("PRAGMA synchronous = FULL").await?;
                        conn.execute("PRAGMA busy_timeout = 10000").await?;
                        conn.execute("PRAGMA foreign_keys = ON").await?;
                    } else {
                        // No transaction of ours waits on its client; one left open by a worker
                        // that was paused or cut off must not keep the job row locked (a
                        // takeover skips locked rows), so the server ends such a session.
                        conn.execute("SET idle_in_transaction_session_timeout = '10s'").await?;
                    }
                    Ok(())
                })
            })
            .connect(&url)
            .await?;
        match backend {
            Backend::Sqlite => SQLITE.run(&pool).await?,
            Backend::Postgres => POSTGRES.run(&pool).await?,
        }
        let events = Arc::new(tokio::sync::watch::Sender::new(0));
        match backend {
            Backend::Postgres => tokio::spawn(listen_for_events(url.clone(), Arc::downgrade(&events))),
            Backend::Sqlite => tokio::spawn(watch_sqlite_commits(url.clone(), Arc::downgrade(&events))),
        };
        Ok(Self { pool, backend, events })
    }

    /// Wakes whenever a job event may have been committed (see `events`).
    pub fn event_signal(&self) -> tokio::sync::watch::Receiver<u64> {
        self.events.subscribe()
    }

    /// After a commit that may have stored job events: wake this process's watchers, and on
    /// PostgreSQL every other process's (`NOTIFY` is delivered at commit).
    pub(crate) async fn announce_events(&self) {
        if self.backend == Backend::Postgres
            && let Err(e) = sqlx::query("SELECT pg_notify($1, '')")
                .bind(EVENTS_CHANNEL)
                .execute(&self.pool)
                .await
        {
            tracing::warn!(error = %e, "could not announce job events to other processes");
        }
        self.events.send_modify(|n| *n = n.wrapping_add(1));
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// A transaction that will write. On SQLite it takes the write lock at `BEGIN IMMEDIATE`
    /// (waiting up to the busy timeout): a deferred transaction that has read cannot upgrade
    /// to a writer after another connection's commit and fails at once with SQLITE_BUSY — seen
    /// as 500s under concurrent load. PostgreSQL's plain BEGIN is right as it is.
    pub(crate) async fn begin_write(&self) -> Result<sqlx::Transaction<'static, sqlx::Any>, sqlx::Error> {
        match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await,
            Backend::Postgres => self.pool.begin().await,
        }
    }

    /// Commits a job transaction and announces the events it may hold.
    pub(crate) async fn commit(&self, tx: sqlx::Transaction<'static, sqlx::Any>) -> Result<(), sqlx::Error> {
        tx.commit().await?;
        self.announce_events().await;
        Ok(())
    }

    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }
}

/// How often SQLite is asked whether another connection committed.
const SQLITE_COMMIT_POLL: Duration = Duration::from_millis(200);

/// SQLite has no NOTIFY: one connection per process asks `PRAGMA data_version` (which changes
/// when any other connection commits) and wakes the watchers when it does — one cheap query per
/// process, instead of two per watcher.
async fn watch_sqlite_commits(url: String, events: std::sync::Weak<tokio::sync::watch::Sender<u64>>) {
    use sqlx::Connection;
    let mut conn = match sqlx::sqlite::SqliteConnection::connect(&url).await {
        Ok(c) => c,
        Err(e) => {
            tracing::warn!(error = %e, "cannot watch the database for other processes' commits");
            return;
        }
    };
    let mut last: Option<i64> = None;
    loop {
        tokio::time::sleep(SQLITE_COMMIT_POLL).await;
        let Some(tx) = events.upgrade() else {
            return;
        };
        match sqlx::query_scalar::<_, i64>("PRAGMA data_version")
            .fetch_one(&mut conn)
            .await
        {
            Ok(v) => {
                if last.is_some_and(|l| l != v) {
                    tx.send_modify(|n| *n = n.wrapping_add(1));
                }
                last = Some(v);
            }
            Err(e) => tracing::debug!(error = %e, "PRAGMA data_version failed"),
        }
    }
}

/// Forwards other processes' job-event announcements to this process's watchers, reconnecting
/// after errors, until the database handle is dropped.
async fn listen_for_events(url: String, events: std::sync::Weak<tokio::sync::watch::Sender<u64>>) {
    loop {
        let listener = async {
            let mut l = sqlx::postgres::PgListener::connect(&url).await?;
            l.listen(EVENTS_CHANNEL).await?;
            Ok::<_, sqlx::Error>(l)
        };
        match listener.await {
            Ok(mut l) => loop {
                match l.recv().await {
                    Ok(_) => match events.upgrade() {
                        Some(tx) => tx.send_modify(|n| *n = n.wrapping_add(1)),
                        None => return,
                    },
                    Err(e) => {
                        tracing::warn!(error = %e, "job-event listener lost its connection; reconnecting");
                        break;
                    }
                }
            },
            Err(e) => tracing::warn!(error = %e, "job-event listener could not connect; retrying"),
        }
        if events.strong_count() == 0 {
            return;
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}
