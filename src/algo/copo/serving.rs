//! The `serving` block of a tabular policy (COPO and BPLC on discrete datasets), written by the
//! trainers and read by the runtime. The table itself is the artifact's `policy.json`: π(a|s),
//! row-major, states × actions.

use serde::{Deserialize, Serialize};

use crate::algo::{Artifact, TrainError};

/// The artifact file that holds the table.
pub const TABLE_FILE: &str = "policy.json";

/// How a tabular policy (and BPLC's mixture) acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyMode {
    /// Sample from π(·|s) with the request's seed (what achieves the projected cost).
    Stochastic,
    /// argmax_a π(a|s).
    Deterministic,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TabularServing {
    pub tabular: TabularSpec,
    /// The job's estimate of the policy's average cost per step (informational).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost_estimate: Option<f64>,
    /// COPO's high-confidence upper bound on that cost (informational).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost_upper_bound: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TabularSpec {
    pub states: usize,
    pub actions: usize,
    /// Artifacts without a mode sampled.
    #[serde(default = "stochastic")]
    pub mode: PolicyMode,
}

impl TabularServing {
    /// A tabular policy's artifact: `policy` (π(a|s), row-major) as [`TABLE_FILE`] and this block.
    pub fn artifact(
        policy: &[f64],
        tabular: TabularSpec,
        cost_estimate: f64,
        cost_upper_bound: Option<f64>,
    ) -> Result<Artifact, TrainError> {
        let compute = |e: serde_json::Error| TrainError::Compute(e.to_string());
        let serving = Self {
            tabular,
            cost_estimate: Some(cost_estimate),
            cost_upper_bound,
        };
        Ok(Artifact {
            files: vec![(TABLE_FILE.into(), serde_json::to_vec(policy).map_err(compute)?)],
            serving: serde_json::to_value(serving).map_err(compute)?,
        })
    }
}

fn stochastic() -> PolicyMode {
    PolicyMode::Stochastic
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::artifact;

    #[test]
    fn tabular_blocks_round_trip_and_old_ones_load() {
        let old = serde_json::json!({"tabular": {"states": 4, "actions": 2}, "cost_estimate": 0.1});
        let s: TabularServing = artifact::serving(&old).expect("an old block");
        assert_eq!(s.tabular.mode, PolicyMode::Stochastic);
        assert_eq!(s.cost_estimate, Some(0.1));
        let back: TabularServing = serde_json::from_value(serde_json::to_value(&s).expect("json")).expect("back");
        assert_eq!(back, s);
        let bad = serde_json::json!({"tabular": {"states": 4, "actions": "two"}});
        let e = artifact::serving::<TabularServing>(&bad).err().map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.starts_with("serving: `tabular.actions`")));
    }
}
