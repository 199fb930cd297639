//! Loaded policies by id: at most `inference.max_loaded_policies`, least recently used evicted
//! first, never an alias's target; concurrent requests for an id that is not loaded share one
//! load (a checkpoint id's load replays its trainer, which must not run once per request).

use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::OnceCell;

use crate::error::ApiError;
use crate::policy::runtime::LoadedPolicy;

type Slot = Arc<OnceCell<Result<Arc<LoadedPolicy>, ApiError>>>;

#[derive(Default)]
struct Inner {
    /// Loaded policies with the tick of their last use.
    loaded: HashMap<String, (Arc<LoadedPolicy>, u64)>,
    tick: u64,
    /// Ids an alias points at: kept loaded whatever the bound.
    pinned: HashSet<String>,
    /// Loads in flight, shared by every request for the id.
    loading: HashMap<String, Slot>,
    /// Loads started (each id's first request, and again after an eviction).
    loads: u64,
}

pub struct PolicyCache {
    inner: Mutex<Inner>,
    capacity: usize,
}

impl PolicyCache {
    pub fn new(capacity: usize) -> Self {
        Self {
            inner: Mutex::default(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock cannot leave the maps inconsistent (each update is
        // one insert or remove), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The loaded policy, marking it used.
    pub fn get(&self, id: &str) -> Option<Arc<LoadedPolicy>> {
        let mut g = self.lock();
        g.tick += 1;
        let tick = g.tick;
        g.loaded.get_mut(id).map(|(p, used)| {
            *used = tick;
            p.clone()
        })
    }

    /// The loaded policy, or the result of `load` — run once for all concurrent callers (if
    /// the caller running it goes away, the next waiter runs it). A failed load is not cached.
    pub async fn get_or_load<F, Fut>(&self, id: &str, load: F) -> Result<Arc<LoadedPolicy>, ApiError>
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<LoadedPolicy, ApiError>>,
    {
        if let Some(p) = self.get(id) {
            return Ok(p);
        }
        let slot = self.lock().loading.entry(id.to_string()).or_default().clone();
        let res = slot
            .get_or_init(|| async move {
                self.lock().loads += 1;
                load().await.map(Arc::new)
            })
            .await
            .clone();
        let mut g = self.lock();
        if g.loading.get(id).is_some_and(|s| Arc::ptr_eq(s, &slot)) {
            g.loading.remove(id);
            if let Ok(p) = &res {
                Self::insert(&mut g, id, p.clone(), self.capacity);
            }
        }
        res
    }

    fn insert(g: &mut Inner, id: &str, p: Arc<LoadedPolicy>, capacity: usize) {
        g.tick += 1;
        let tick = g.tick;
        g.loaded.insert(id.to_string(), (p, tick));
        while g.loaded.len() > capacity {
            let victim = g
                .loaded
                .iter()
                .filter(|(k, _)| !g.pinned.contains(*k) && k.as_str() != id)
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| k.clone());
            match victim {
                Some(k) => {
                    g.loaded.remove(&k);
                    tracing::info!(policy = %k, "policy evicted from the cache (inference.max_loaded_policies)");
                }
                // Everything else is pinned: aliases' targets stay loaded over the bound.
                None => break,
            }
        }
        metrics::gauge!("warden_policies_loaded").set(g.loaded.len() as f64);
    }

    /// Replaces the set of ids kept loaded regardless of use (the aliases' targets).
    pub fn set_pinned(&self, ids: HashSet<String>) {
        self.lock().pinned = ids;
    }

    /// Ids loaded now, and how many loads have started since the server began.
    pub fn stats(&self) -> (Vec<String>, u64) {
        let g = self.lock();
        let mut ids: Vec<String> = g.loaded.keys().cloned().collect();
        ids.sort();
        (ids, g.loads)
    }
}
