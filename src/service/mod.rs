//! The domain layer the REST and gRPC handlers share: open the stores, authorize, and the
//! dataset and token operations. Handlers parse, call one function here, and map errors.

pub mod datasets;
pub mod jobs;
pub mod metric_labels;
pub mod policies;
pub mod policy_cache;
pub mod revocation;
pub mod tokens;

use std::collections::HashSet;
use std::sync::Arc;

use crate::auth::{self, AuthError, Scope, Scopes};
use crate::config::Config;
use crate::error::ApiError;
use crate::store::{Blobs, Db, StoreError};

pub use datasets::DatasetRecord;
pub use tokens::{NewToken, TokenInfo};

/// Application state: configuration and stores.
pub struct Warden {
    pub config: Config,
    pub db: Db,
    pub blobs: Blobs,
    /// Bounds concurrent uploads; beyond it requests are shed with 429.
    upload_slots: Arc<tokio::sync::Semaphore>,
    /// Open job watchers (WatchJob, SSE events): `server.max_watchers`.
    pub watch_slots: Arc<tokio::sync::Semaphore>,
    /// Inference admission: `inference.max_concurrent` permits; a call without one is refused.
    pub infer_slots: Arc<tokio::sync::Semaphore>,
    /// Loaded policies by id (bounded, single-flight loads).
    pub policy_cache: policy_cache::PolicyCache,
    /// The act metrics' `policy` label values (`telemetry.max_policy_labels`).
    pub policy_labels: metric_labels::PolicyLabels,
    /// Wakes idle workers of this process when a job is queued.
    pub job_notify: tokio::sync::Notify,
    /// Startup aliases not yet loaded and warm, with the latest problem (see `/readyz`).
    pub startup_pending: std::sync::Mutex<std::collections::BTreeMap<String, String>>,
    /// Stop flags of the jobs running in this process, so a cancel takes effect at once.
    running: std::sync::Mutex<std::collections::HashMap<String, Arc<std::sync::atomic::AtomicU8>>>,
}

/// Who made a request.
#[derive(Debug, Clone)]
pub struct Caller {
    /// Token id, or `None` when auth is disabled.
    pub token_id: Option<String>,
}

impl Warden {
    /// Opens the data directory and database, creating and migrating them.
    pub async fn open(config: Config) -> Result<Arc<Self>, StoreError> {
        let dir = config.storage.data_dir.clone();
        let blobs = tokio::task::spawn_blocking(move || Blobs::open(&dir))
            .await
            .map_err(|e| StoreError::Io(std::io::Error::other(e)))??;
        let db = Db::open(&config.database_url()).await?;
        let upload_slots = Arc::new(tokio::sync::Semaphore::new(
            config.datasets.max_concurrent_uploads as usize,
        ));
        let infer_slots = Arc::new(tokio::sync::Semaphore::new(config.inference.max_concurrent as usize));
        let watch_slots = Arc::new(tokio::sync::Semaphore::new(config.server.max_watchers));
        Ok(Arc::new(Self {
            db,
            blobs,
            upload_slots,
            infer_slots,
            watch_slots,
            policy_cache: policy_cache::PolicyCache::new(config.inference.max_loaded_policies),
            policy_labels: metric_labels::PolicyLabels::new(config.telemetry.max_policy_labels),
            job_notify: tokio::sync::Notify::new(),
            startup_pending: std::sync::Mutex::new(
                config
                    .inference
                    .startup_aliases
                    .iter()
                    .map(|a| (a.clone(), "not loaded yet".to_string()))
                    .collect(),
            ),
            running: Default::default(),
            config,
        }))
    }

    /// Removes what a crash left half-written: scratch uploads and dataset directories
    /// without a row. Called by the serving process before it accepts requests (never by
    /// side commands such as `warden token`, which may run beside a live server).
    pub async fn recover(&self) -> Result<(), StoreError> {
        let known: HashSet<String> = self.db.dataset_ids().await?.into_iter().collect();
        let blobs = self.blobs.clone();
        let (scratch, orphans) = tokio::task::spawn_blocking(move || {
            Ok::<_, StoreError>((blobs.clear_scratch()?, blobs.sweep_orphans(&known)?))
        })
        .await
        .map_err(|e| StoreError::Io(std::io::Error::other(e)))??;
        if scratch + orphans > 0 {
            tracing::warn!(scratch, orphans, "removed leftovers of interrupted uploads");
        }
        Ok(())
    }

    /// When auth is on and no token exists yet, creates an admin token and writes its secret
    /// to `<data_dir>/admin.token` (mode 0600). Returns the secret so the caller can print it.
    pub async fn bootstrap_admin_token(&self) -> Result<Option<NewToken>, ApiError> {
        if !self.config.auth.enabled || self.db.count_tokens().await? > 0 {
            return Ok(None);
        }
        let token = self
            .create_token("admin (first start)", Scopes(vec![Scope::Admin]))
            .await?;
        let path = self.config.storage.data_dir.join("admin.token");
        write_secret_file(&path, &token.secret)
            .map_err(|e| ApiError::internal(format!("writing {}: {e}", path.display())))?;
        Ok(Some(token))
    }

    /// Checks the `Authorization` header value against the token store.
    pub async fn authorize(&self, header: Option<&str>, needed: Scope) -> Result<Caller, ApiError> {
        if !self.config.auth.enabled {
            return Ok(Caller { token_id: None });
        }
        let secret = auth::bearer(header)?;
        let row = self
            .db
            .token_by_hash(&auth::hash_secret(secret))
            .await?
            .ok_or(AuthError::Invalid)?;
        let scopes = Scopes::parse(&row.scopes)?;
        if !scopes.allows(needed) {
            return Err(AuthError::Scope {
                needed,
                has: scopes.to_list(),
            }
            .into());
        }
        Ok(Caller { token_id: Some(row.id) })
    }

    pub(crate) fn register_running(&self, job_id: &str, stop: Arc<std::sync::atomic::AtomicU8>) {
        if let Ok(mut m) = self.running.lock() {
            m.insert(job_id.to_string(), stop);
        }
    }

    pub(crate) fn unregister_running(&self, job_id: &str) {
        if let Ok(mut m) = self.running.lock() {
            m.remove(job_id);
        }
    }

    /// Raises the stop flag of a job running in this process (no-op otherwise).
    pub(crate) fn signal_running(&self, job_id: &str, stop: crate::algo::Stop) {
        if let Ok(m) = self.running.lock()
            && let Some(flag) = m.get(job_id)
        {
            let code = crate::jobs::context::stop_code(stop);
            let _ = flag.compare_exchange(
                0,
                code,
                std::sync::atomic::Ordering::Relaxed,
                std::sync::atomic::Ordering::Relaxed,
            );
        }
    }

    /// Number of uploads being processed now.
    pub fn uploads_in_progress(&self) -> usize {
        self.config.datasets.max_concurrent_uploads as usize - self.upload_slots.available_permits()
    }

    /// Clamps a requested page size to the configured bounds.
    pub fn page_size(&self, limit: Option<u32>) -> u32 {
        let d = &self.config.datasets;
        limit
            .filter(|&l| l > 0)
            .unwrap_or(d.default_page_size)
            .min(d.max_page_size)
    }
}

fn write_secret_file(path: &std::path::Path, secret: &str) -> std::io::Result<()> {
    use std::io::Write;
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(0o600);
    }
    let mut f = opts.open(path)?;
    f.write_all(secret.as_bytes())?;
    f.write_all(b"\n")?;
    f.sync_all()
}
