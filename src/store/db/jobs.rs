//! The job queue, its events, metrics, checkpoints and policy artifacts.

use sqlx::Row;
use sqlx::any::AnyRow;

use super::{Backend, Db, is_unique_violation};
use crate::store::StoreError;

/// The claim a worker holds on a job (its fencing token): the worker's writes for the job land
/// only while the job is still running under this owner and attempt. A worker that was paused
/// past its lease, or lost it, is refused by the database itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Claim {
    pub job_id: String,
    pub owner: String,
    pub attempt: i64,
}

/// The database's clock in epoch milliseconds, as SQL: lease and backoff times are read from it,
/// never from a worker host's clock (hosts disagree; the database is the one judge). Statements
/// write `{now}` where they read it; [`Db::clocked`] fills in the backend's expression.
const SQLITE_NOW: &str = "CAST((julianday('now') - 2440587.5) * 86400000.0 AS INTEGER)";
const POSTGRES_NOW: &str = "CAST(EXTRACT(EPOCH FROM clock_timestamp()) * 1000 AS BIGINT)";

const HOLDS: &str = "SELECT 1 FROM jobs WHERE id = $1 AND lease_owner = $2 AND attempts = $3 AND state = 'running'";
const HOLDS_LOCKED: &str =
    "SELECT 1 FROM jobs WHERE id = $1 AND lease_owner = $2 AND attempts = $3 AND state = 'running' FOR SHARE";

/// Events read per query: a watcher of a long job pages through them.
pub const EVENT_PAGE: i64 = 500;

#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    pub id: String,
    pub algorithm: String,
    pub dataset_id: Option<String>,
    pub config: String,
    pub seed: i64,
    pub priority: i64,
    pub max_attempts: i64,
    pub attempts: i64,
    pub idempotency_key: Option<String>,
    pub state: String,
    pub cancel_requested: bool,
    pub lease_owner: Option<String>,
    pub lease_expires_ms: Option<i64>,
    pub not_before_ms: i64,
    pub progress: Option<String>,
    pub error: Option<String>,
    pub result: Option<String>,
    pub policy_id: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub updated_ms: i64,
    /// The submitting request's W3C `traceparent`, when it was traced.
    pub traceparent: Option<String>,
}

macro_rules! job_cols {
    () => {
        "id, algorithm, dataset_id, config, seed, priority, max_attempts, attempts, idempotency_key, state, \
         cancel_requested, lease_owner, lease_expires_ms, not_before_ms, progress, error, result, policy_id, created_at, \
         started_at, finished_at, updated_ms, traceparent"
    };
}

// JobRow and CheckpointRow are read by hand: their flags are INTEGER columns, which the Any
// driver decodes only as i64 (never as bool), and FromRow has no per-field conversion for that.
fn job(r: &AnyRow) -> Result<JobRow, sqlx::Error> {
    Ok(JobRow {
        id: r.try_get("id")?,
        algorithm: r.try_get("algorithm")?,
        dataset_id: r.try_get("dataset_id")?,
        config: r.try_get("config")?,
        seed: r.try_get("seed")?,
        priority: r.try_get("priority")?,
        max_attempts: r.try_get("max_attempts")?,
        attempts: r.try_get("attempts")?,
        idempotency_key: r.try_get("idempotency_key")?,
        state: r.try_get("state")?,
        cancel_requested: r.try_get::<i64, _>("cancel_requested")? != 0,
        lease_owner: r.try_get("lease_owner")?,
        lease_expires_ms: r.try_get("lease_expires_ms")?,
        not_before_ms: r.try_get("not_before_ms")?,
        progress: r.try_get("progress")?,
        error: r.try_get("error")?,
        result: r.try_get("result")?,
        policy_id: r.try_get("policy_id")?,
        created_at: r.try_get("created_at")?,
        started_at: r.try_get("started_at")?,
        finished_at: r.try_get("finished_at")?,
        updated_ms: r.try_get("updated_ms")?,
        traceparent: r.try_get("traceparent")?,
    })
}

#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    pub state: Option<String>,
    pub algorithm: Option<String>,
    pub cursor: Option<String>,
    pub limit: u32,
}

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct EventRow {
    pub id: i64,
    pub job_id: String,
    pub at: String,
    pub kind: String,
    pub data: String,
}

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct MetricRow {
    pub phase: String,
    pub step: i64,
    pub name: String,
    pub value: f64,
    pub at_ms: i64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointRow {
    pub id: String,
    pub job_id: String,
    pub phase: String,
    pub step: i64,
    pub path: String,
    pub sha256: String,
    pub size_bytes: i64,
    pub is_final: bool,
    pub created_at: String,
}

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct PolicyRow {
    pub id: String,
    pub job_id: Option<String>,
    pub algorithm: String,
    pub dataset_id: Option<String>,
    pub manifest: String,
    pub created_at: String,
}

fn checkpoint(r: &AnyRow) -> Result<CheckpointRow, sqlx::Error> {
    Ok(CheckpointRow {
        id: r.try_get("id")?,
        job_id: r.try_get("job_id")?,
        phase: r.try_get("phase")?,
        step: r.try_get("step")?,
        path: r.try_get("path")?,
        sha256: r.try_get("sha256")?,
        size_bytes: r.try_get("size_bytes")?,
        is_final: r.try_get::<i64, _>("is_final")? != 0,
        created_at: r.try_get("created_at")?,
    })
}

impl Db {
    /// Inserts a queued job. With an idempotency key that exists already, returns the existing
    /// job and `false`.
    pub async fn insert_job(&self, j: &JobRow) -> Result<(JobRow, bool), StoreError> {
        let mut tx = self.begin_write().await?;
        let res = sqlx::query(
            "INSERT INTO jobs (id, algorithm, dataset_id, config, seed, priority, max_attempts, attempts, idempotency_key, \
             state, cancel_requested, not_before_ms, created_at, updated_ms, traceparent) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, 0, $8, 'queued', 0, 0, $9, $10, $11)",
        )
        .bind(&j.id)
        .bind(&j.algorithm)
        .bind(&j.dataset_id)
        .bind(&j.config)
        .bind(j.seed)
        .bind(j.priority)
        .bind(j.max_attempts)
        .bind(&j.idempotency_key)
        .bind(&j.created_at)
        .bind(j.updated_ms)
        .bind(&j.traceparent)
        .execute(&mut *tx)
        .await;
        match res {
            Ok(_) => {
                state_event_tx(&mut tx, &j.id, 1, r#"{"state":"queued"}"#).await?;
                self.commit(tx).await?;
                Ok((
                    self.job(&j.id)
                        .await?
                        .ok_or_else(|| StoreError::NotFound(j.id.clone()))?,
                    true,
                ))
            }
            Err(e) if is_unique_violation(&e) && j.idempotency_key.is_some() => {
                drop(tx);
                let r = sqlx::query(concat!("SELECT ", job_cols!(), " FROM jobs WHERE idempotency_key = $1"))
                    .bind(&j.idempotency_key)
                    .fetch_one(&self.pool)
                    .await?;
                Ok((job(&r)?, false))
            }
            Err(e) => Err(e.into()),
        }
    }

    pub async fn job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let r = sqlx::query(concat!("SELECT ", job_cols!(), " FROM jobs WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r.as_ref().map(job).transpose()?)
    }

    pub async fn jobs(&self, f: &JobFilter) -> Result<Vec<JobRow>, StoreError> {
        let rows = sqlx::query(concat!(
            "SELECT ",
            job_cols!(),
            " FROM jobs WHERE id > $1 AND ($2 = '' OR state = $2) AND ($3 = '' OR algorithm = $3) ORDER BY id LIMIT $4"
        ))
        .bind(f.cursor.clone().unwrap_or_default())
        .bind(f.state.clone().unwrap_or_default())
        .bind(f.algorithm.clone().unwrap_or_default())
        .bind(i64::from(f.limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.iter().map(job).collect::<Result<_, _>>()?)
    }

    /// Counts jobs per state (for metrics).
    pub async fn job_counts(&self) -> Result<Vec<(String, i64)>, StoreError> {
        let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state")
            .fetch_all(&self.pool)
            .await?;
        Ok(rows
            .iter()
            .map(|r| Ok((r.try_get("state")?, r.try_get("n")?)))
            .collect::<Result<_, sqlx::Error>>()?)
    }

    /// Fails running jobs whose lease expired (by the database's clock) and that have no
    /// attempts left.
    pub async fn fail_exhausted(&self, at: &str) -> Result<Vec<String>, StoreError> {
        let q = self.clocked(
            "UPDATE jobs SET state = 'failed', lease_owner = NULL, finished_at = $1, updated_ms = {now}, \
             error = 'the worker vanished (lease expired) on the last attempt' \
             WHERE state = 'running' AND lease_expires_ms < {now} AND attempts >= max_attempts RETURNING id",
        );
        let mut tx = self.begin_write().await?;
        let rows = sqlx::query(q).bind(at).fetch_all(&mut *tx).await?;
        let ids: Vec<String> = rows
            .iter()
            .map(|r| r.try_get::<String, _>("id"))
            .collect::<Result<_, _>>()?;
        for id in &ids {
            let ev = r#"{"state":"failed","error":"the worker vanished (lease expired) on the last attempt"}"#;
            state_event_tx(&mut tx, id, 1, ev).await?;
        }
        self.commit(tx).await?;
        Ok(ids)
    }

    /// Claims the highest-priority, oldest runnable job: queued and past its backoff, or
    /// running with an expired lease (its worker died). One statement, so two workers never
    /// claim the same job: SQLite serializes writers; PostgreSQL skips rows another
    /// transaction has locked.
    pub async fn claim_job(&self, owner: &str, lease_ms: i64, at: &str) -> Result<Option<JobRow>, StoreError> {
        let template = concat!(
            "UPDATE jobs SET state = 'running', lease_owner = $1, lease_expires_ms = {now} + $2, \
             attempts = attempts + 1, started_at = COALESCE(started_at, $3), updated_ms = {now} \
             WHERE id = (SELECT id FROM jobs WHERE ((state = 'queued' AND not_before_ms <= {now}) \
             OR (state = 'running' AND lease_expires_ms < {now} AND attempts < max_attempts)) \
             ORDER BY priority DESC, id ASC LIMIT 1{skip_locked}) RETURNING ",
            job_cols!()
        );
        // PostgreSQL skips rows another claim holds; SQLite serializes writers anyway.
        let skip_locked = match self.backend {
            Backend::Sqlite => "",
            Backend::Postgres => " FOR UPDATE SKIP LOCKED",
        };
        let q = self.clocked(&template.replace("{skip_locked}", skip_locked));
        let mut tx = self.begin_write().await?;
        let r = sqlx::query(q)
            .bind(owner)
            .bind(lease_ms)
            .bind(at)
            .fetch_optional(&mut *tx)
            .await?;
        let claimed = r.as_ref().map(job).transpose()?;
        if let Some(j) = &claimed {
            let ev = serde_json::json!({"state": "running", "attempt": j.attempts, "worker": owner}).to_string();
            state_event_tx(&mut tx, &j.id, 1, &ev).await?;
        }
        self.commit(tx).await?;
        Ok(claimed)
    }

    /// Extends a lease. `None` when this worker no longer holds the job (lease lost);
    /// otherwise whether cancellation was requested.
    pub async fn heartbeat(&self, claim: &Claim, lease_ms: i64) -> Result<Option<bool>, StoreError> {
        let q = self.clocked(
            "UPDATE jobs SET lease_expires_ms = {now} + $4, updated_ms = {now} \
             WHERE id = $1 AND lease_owner = $2 AND attempts = $3 AND state = 'running' RETURNING cancel_requested",
        );
        let r = sqlx::query(q)
            .bind(&claim.job_id)
            .bind(&claim.owner)
            .bind(claim.attempt)
            .bind(lease_ms)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r.map(|r| r.try_get::<i64, _>("cancel_requested").map(|c| c != 0))
            .transpose()?)
    }

    /// Ends a job this worker holds: `succeeded` (registering its policy in the same
    /// transaction), `failed` or `cancelled`. `false` when the claim is not held: nothing is
    /// written, the policy row included.
    #[allow(clippy::too_many_arguments)]
    pub async fn finish_job(
        &self,
        claim: &Claim,
        state: &str,
        error: Option<&str>,
        result: Option<&str>,
        policy: Option<&PolicyRow>,
        now_ms: i64,
        at: &str,
        event: &str,
    ) -> Result<bool, StoreError> {
        let mut tx = self.begin_write().await?;
        let res = sqlx::query(
            "UPDATE jobs SET state = $4, error = $5, result = $6, policy_id = $7, lease_owner = NULL, lease_expires_ms = NULL, \
             finished_at = $9, updated_ms = $8 WHERE id = $1 AND lease_owner = $2 AND attempts = $3 AND state = 'running'",
        )
        .bind(&claim.job_id)
        .bind(&claim.owner)
        .bind(claim.attempt)
        .bind(state)
        .bind(error)
        .bind(result)
        .bind(policy.map(|p| p.id.as_str()))
        .bind(now_ms)
        .bind(at)
        .execute(&mut *tx)
        .await?;
        let changed = state_event_tx(&mut tx, &claim.job_id, res.rows_affected(), event).await?;
        if changed && let Some(p) = policy {
            insert_policy_tx(&mut tx, p).await?;
        }
        self.commit(tx).await?;
        Ok(changed)
    }

    /// Puts a failed attempt back in the queue, runnable `backoff_ms` from now (the database's
    /// clock).
    pub async fn retry_job(
        &self,
        claim: &Claim,
        error: &str,
        backoff_ms: i64,
        event: &str,
    ) -> Result<bool, StoreError> {
        let q = self.clocked(
            "UPDATE jobs SET state = 'queued', error = $4, not_before_ms = {now} + $5, lease_owner = NULL, \
             lease_expires_ms = NULL, updated_ms = {now} \
             WHERE id = $1 AND lease_owner = $2 AND attempts = $3 AND state = 'running'",
        );
        let mut tx = self.begin_write().await?;
        let res = sqlx::query(q)
            .bind(&claim.job_id)
            .bind(&claim.owner)
            .bind(claim.attempt)
            .bind(error)
            .bind(backoff_ms)
            .execute(&mut *tx)
            .await?;
        let changed = state_event_tx(&mut tx, &claim.job_id, res.rows_affected(), event).await?;
        self.commit(tx).await?;
        Ok(changed)
    }

    /// The database's clock (epoch milliseconds): what leases and backoffs are measured by.
    pub async fn clock_ms(&self) -> Result<i64, StoreError> {
        let q = self.clocked("SELECT {now}");
        Ok(sqlx::query_scalar::<_, i64>(q).fetch_one(&self.pool).await?)
    }

    /// Gives a job back on shutdown without spending an attempt.
    pub async fn release_job(&self, claim: &Claim, now_ms: i64, event: &str) -> Result<bool, StoreError> {
        let mut tx = self.begin_write().await?;
        let res = sqlx::query(
            "UPDATE jobs SET state = 'queued', attempts = attempts - 1, lease_owner = NULL, lease_expires_ms = NULL, \
             not_before_ms = 0, updated_ms = $4 WHERE id = $1 AND lease_owner = $2 AND attempts = $3 AND state = 'running'",
        )
        .bind(&claim.job_id)
        .bind(&claim.owner)
        .bind(claim.attempt)
        .bind(now_ms)
        .execute(&mut *tx)
        .await?;
        let changed = state_event_tx(&mut tx, &claim.job_id, res.rows_affected(), event).await?;
        self.commit(tx).await?;
        Ok(changed)
    }

    /// Cancels a queued job at once, or flags a running one for its worker. Returns the row
    /// after the change; terminal jobs are returned unchanged.
    pub async fn cancel_job(&self, id: &str, now_ms: i64, at: &str) -> Result<Option<JobRow>, StoreError> {
        let mut tx = self.begin_write().await?;
        let res = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', finished_at = $3, updated_ms = $2 WHERE id = $1 AND state = 'queued'",
        )
        .bind(id)
        .bind(now_ms)
        .bind(at)
        .execute(&mut *tx)
        .await?;
        state_event_tx(&mut tx, id, res.rows_affected(), r#"{"state":"cancelled"}"#).await?;
        self.commit(tx).await?;
        sqlx::query("UPDATE jobs SET cancel_requested = 1, updated_ms = $2 WHERE id = $1 AND state = 'running'")
            .bind(id)
            .bind(now_ms)
            .execute(&self.pool)
            .await?;
        self.job(id).await
    }

    /// A write transaction in which `claim` is held (PostgreSQL: the job row is share-locked
    /// until commit, so a concurrent claim waits); `None` when it is not held any more.
    /// `sql` with the backend's clock expression in place of every `{now}`. Safe to run: both
    /// the statements and the expressions are constants of this module.
    fn clocked(&self, sql: &str) -> sqlx::AssertSqlSafe<String> {
        let now = match self.backend {
            Backend::Sqlite => SQLITE_NOW,
            Backend::Postgres => POSTGRES_NOW,
        };
        sqlx::AssertSqlSafe(sql.replace("{now}", now))
    }

    async fn fenced(&self, claim: &Claim) -> Result<Option<sqlx::Transaction<'static, sqlx::Any>>, StoreError> {
        let mut tx = self.begin_write().await?;
        let q = match self.backend {
            Backend::Sqlite => HOLDS,
            Backend::Postgres => HOLDS_LOCKED,
        };
        let held = sqlx::query(q)
            .bind(&claim.job_id)
            .bind(&claim.owner)
            .bind(claim.attempt)
            .fetch_optional(&mut *tx)
            .await?
            .is_some();
        if held {
            Ok(Some(tx))
        } else {
            tx.rollback().await?;
            Ok(None)
        }
    }

    /// Records a job event under `claim`; `false` (nothing written) when it is not held.
    pub async fn insert_event(&self, claim: &Claim, at: &str, kind: &str, data: &str) -> Result<bool, StoreError> {
        let Some(mut tx) = self.fenced(claim).await? else {
            return Ok(false);
        };
        sqlx::query("INSERT INTO job_events (job_id, at, kind, data) VALUES ($1, $2, $3, $4)")
            .bind(&claim.job_id)
            .bind(at)
            .bind(kind)
            .bind(data)
            .execute(&mut *tx)
            .await?;
        self.commit(tx).await?;
        Ok(true)
    }

    /// How many events of `kind` the job has (trainer crashes are counted this way).
    pub async fn count_events(&self, job_id: &str, kind: &str) -> Result<i64, StoreError> {
        let row = sqlx::query("SELECT COUNT(*) AS n FROM job_events WHERE job_id = $1 AND kind = $2")
            .bind(job_id)
            .bind(kind)
            .fetch_one(&self.pool)
            .await?;
        Ok(row.try_get::<i64, _>("n")?)
    }

    /// At most [`EVENT_PAGE`] events after `after` (callers page on).
    pub async fn events_after(&self, job_id: &str, after: i64) -> Result<Vec<EventRow>, StoreError> {
        Ok(sqlx::query_as::<_, EventRow>(
            "SELECT id, job_id, at, kind, data FROM job_events WHERE job_id = $1 AND id > $2 ORDER BY id LIMIT $3",
        )
        .bind(job_id)
        .bind(after)
        .bind(EVENT_PAGE)
        .fetch_all(&self.pool)
        .await?)
    }

    /// A progress report under `claim`, in one transaction: the job's progress, its metric
    /// points and a `progress` event. `false` (nothing written) when the claim is not held.
    pub async fn record_progress(
        &self,
        claim: &Claim,
        progress: &str,
        rows: &[MetricRow],
        now_ms: i64,
        at: &str,
    ) -> Result<bool, StoreError> {
        let Some(mut tx) = self.fenced(claim).await? else {
            return Ok(false);
        };
        sqlx::query("UPDATE jobs SET progress = $2, updated_ms = $3 WHERE id = $1")
            .bind(&claim.job_id)
            .bind(progress)
            .bind(now_ms)
            .execute(&mut *tx)
            .await?;
        for m in rows {
            sqlx::query(
                "INSERT INTO job_metrics (job_id, phase, step, name, value, at_ms) VALUES ($1, $2, $3, $4, $5, $6)",
            )
            .bind(&claim.job_id)
            .bind(&m.phase)
            .bind(m.step)
            .bind(&m.name)
            .bind(m.value)
            .bind(m.at_ms)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query("INSERT INTO job_events (job_id, at, kind, data) VALUES ($1, $2, 'progress', $3)")
            .bind(&claim.job_id)
            .bind(at)
            .bind(progress)
            .execute(&mut *tx)
            .await?;
        self.commit(tx).await?;
        Ok(true)
    }

    pub async fn metrics(&self, job_id: &str) -> Result<Vec<MetricRow>, StoreError> {
        Ok(sqlx::query_as::<_, MetricRow>(
            "SELECT phase, step, name, value, at_ms FROM job_metrics WHERE job_id = $1 ORDER BY name, step",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?)
    }

    /// Registers a checkpoint under `claim`; `false` (nothing written) when it is not held.
    pub async fn insert_checkpoint(&self, claim: &Claim, c: &CheckpointRow) -> Result<bool, StoreError> {
        let Some(mut tx) = self.fenced(claim).await? else {
            return Ok(false);
        };
        insert_checkpoint_tx(&mut tx, c).await?;
        tx.commit().await?;
        Ok(true)
    }

    /// One checkpoint by id.
    pub async fn checkpoint(&self, id: &str) -> Result<Option<CheckpointRow>, StoreError> {
        let row = sqlx::query(
            "SELECT id, job_id, phase, step, path, sha256, size_bytes, is_final, created_at FROM checkpoints WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        Ok(row.as_ref().map(checkpoint).transpose()?)
    }

    /// A job's checkpoints, newest first.
    pub async fn checkpoints(&self, job_id: &str) -> Result<Vec<CheckpointRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT id, job_id, phase, step, path, sha256, size_bytes, is_final, created_at FROM checkpoints \
             WHERE job_id = $1 ORDER BY step DESC, created_at DESC",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.iter().map(checkpoint).collect::<Result<_, _>>()?)
    }

    /// Deletes a checkpoint row of the claimed job (retention); `false` when the claim is not
    /// held, so a stale worker cannot prune what the current one resumes from.
    pub async fn delete_checkpoint(&self, claim: &Claim, id: &str) -> Result<bool, StoreError> {
        let Some(mut tx) = self.fenced(claim).await? else {
            return Ok(false);
        };
        sqlx::query("DELETE FROM checkpoints WHERE id = $1 AND job_id = $2")
            .bind(id)
            .bind(&claim.job_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Registers an imported policy (a trained one is registered by `finish_job`).
    pub async fn insert_policy(&self, p: &PolicyRow) -> Result<(), StoreError> {
        let mut tx = self.begin_write().await?;
        insert_policy_tx(&mut tx, p).await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn policy(&self, id: &str) -> Result<Option<PolicyRow>, StoreError> {
        let r = sqlx::query_as::<_, PolicyRow>(
            "SELECT id, job_id, algorithm, dataset_id, manifest, created_at FROM policies WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        Ok(r)
    }

    pub async fn policies(&self, cursor: Option<&str>, limit: u32) -> Result<Vec<PolicyRow>, StoreError> {
        let rows = sqlx::query_as::<_, PolicyRow>(
            "SELECT id, job_id, algorithm, dataset_id, manifest, created_at FROM policies WHERE id > $1 ORDER BY id LIMIT $2",
        )
        .bind(cursor.unwrap_or(""))
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }
}

async fn insert_checkpoint_tx(
    tx: &mut sqlx::Transaction<'static, sqlx::Any>,
    c: &CheckpointRow,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO checkpoints (id, job_id, phase, step, path, sha256, size_bytes, is_final, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(&c.id)
    .bind(&c.job_id)
    .bind(&c.phase)
    .bind(c.step)
    .bind(&c.path)
    .bind(&c.sha256)
    .bind(c.size_bytes)
    .bind(i64::from(c.is_final))
    .bind(&c.created_at)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

async fn insert_policy_tx(tx: &mut sqlx::Transaction<'static, sqlx::Any>, p: &PolicyRow) -> Result<(), StoreError> {
    sqlx::query("INSERT INTO policies (id, job_id, algorithm, dataset_id, manifest, created_at) VALUES ($1, $2, $3, $4, $5, $6)")
        .bind(&p.id)
        .bind(&p.job_id)
        .bind(&p.algorithm)
        .bind(&p.dataset_id)
        .bind(&p.manifest)
        .bind(&p.created_at)
        .execute(&mut **tx)
        .await?;
    Ok(())
}

/// Records a state event in the same transaction as the state change it describes, so an
/// event stream never sees the new state without its event. The caller commits.
async fn state_event_tx(
    tx: &mut sqlx::Transaction<'static, sqlx::Any>,
    job_id: &str,
    changed: u64,
    data: &str,
) -> Result<bool, StoreError> {
    if changed > 0 {
        sqlx::query("INSERT INTO job_events (job_id, at, kind, data) VALUES ($1, $2, 'state', $3)")
            .bind(job_id)
            .bind(crate::store::now_rfc3339())
            .bind(data)
            .execute(&mut **tx)
            .await?;
    }
    Ok(changed > 0)
}
