//! Long-lived streams (ActStream, WatchJob, SSE events) end soon after their token is revoked
//! (or loses the scope): the token is checked again every `RECHECK` while the stream is open,
//! whether or not items flow.

use std::sync::Arc;
use std::time::Duration;

use futures_util::{Stream, StreamExt};

use super::Warden;
use crate::auth::Scope;
use crate::error::{ApiError, Code};

/// How often an open stream re-checks its token: a revoked token's streams end within this
/// (plus one database lookup).
pub const RECHECK: Duration = Duration::from_secs(2);

struct State<S> {
    inner: S,
    warden: Arc<Warden>,
    header: Option<String>,
    scope: Scope,
    tick: tokio::time::Interval,
    done: bool,
}

impl Warden {
    /// `inner`, ended with an error item when the token that opened it stops authorizing
    /// `scope` (revoked, or its scopes changed).
    pub fn while_authorized<S, T, E>(
        self: &Arc<Self>,
        header: Option<String>,
        scope: Scope,
        inner: S,
    ) -> impl Stream<Item = Result<T, E>> + Send + 'static
    where
        S: Stream<Item = Result<T, E>> + Send + Unpin + 'static,
        T: Send + 'static,
        E: From<ApiError> + Send + 'static,
    {
        let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + RECHECK, RECHECK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let state = State {
            inner,
            warden: self.clone(),
            header,
            scope,
            tick,
            done: false,
        };
        futures_util::stream::unfold(state, |mut st| async move {
            if st.done {
                return None;
            }
            loop {
                tokio::select! {
                    item = st.inner.next() => return item.map(|i| (i, st)),
                    _ = st.tick.tick() => match st.warden.authorize(st.header.as_deref(), st.scope).await {
                        Err(e) if matches!(e.code, Code::Unauthenticated | Code::PermissionDenied) => {
                            tracing::info!(error = %e, "stream ended: its token no longer authorizes it");
                            st.done = true;
                            let e = ApiError::new(e.code, format!("stream ended: {}", e.message));
                            return Some((Err(E::from(e)), st));
                        }
                        // A database hiccup does not end a healthy stream; the next check decides.
                        Err(e) => tracing::warn!(error = %e, "could not re-check a stream's token"),
                        Ok(_) => {}
                    },
                }
            }
        })
    }
}
