//! The `policy` label of the act metrics: the alias when the request named one (what an operator
//! deploys and watches), else the policy id — and at most `telemetry.max_policy_labels` distinct
//! values per process, beyond which calls count under `other`, so a server that has served
//! thousands of policies does not grow thousands of series.

use std::collections::HashSet;
use std::sync::Mutex;

/// The label of calls beyond the cap.
pub const OTHER: &str = "other";

pub struct PolicyLabels {
    max: usize,
    seen: Mutex<HashSet<String>>,
}

impl PolicyLabels {
    pub fn new(max: usize) -> Self {
        Self {
            max,
            seen: Mutex::new(HashSet::new()),
        }
    }

    /// The label for a call that named `requested` and was served by policy `id`.
    pub fn label(&self, requested: &str, id: &str) -> String {
        let named_alias = !requested.is_empty()
            && !requested.starts_with(super::policies::POLICY_PREFIX)
            && !requested.starts_with(crate::algo::registry::CHECKPOINT_PREFIX);
        let wanted = if named_alias { requested } else { id };
        let mut seen = self.seen.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if seen.contains(wanted) {
            return wanted.to_string();
        }
        if seen.len() < self.max {
            seen.insert(wanted.to_string());
            exported_at_zero(wanted);
            return wanted.to_string();
        }
        if seen.insert(OTHER.to_string()) {
            exported_at_zero(OTHER);
        }
        OTHER.to_string()
    }
}

/// A label's refusal counter exists from its first call, at 0, so the dashboard's and the
/// alerts' queries find a series before the first refusal.
fn exported_at_zero(label: &str) {
    metrics::counter!("warden_act_rejected_total", "policy" => label.to_string(), "reason" => "overload").increment(0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aliases_label_their_calls_and_the_count_is_capped() {
        let l = PolicyLabels::new(2);
        assert_eq!(l.label("prod", "pol_a"), "prod");
        assert_eq!(l.label("pol_a", "pol_a"), "pol_a");
        assert_eq!(l.label("pol_b", "pol_b"), OTHER);
        assert_eq!(l.label("prod", "pol_b"), "prod", "a label already seen stays");
        assert_eq!(l.label("", "pol_a"), "pol_a");
    }
}
