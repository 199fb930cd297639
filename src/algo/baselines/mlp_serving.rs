//! The `serving` block of an MLP policy artifact (behaviour cloning, neural COPO's Gaussian
//! actors, episode-bc's mixture with its cost gate): one type for the trainers that write it and
//! the runtime that reads it. Keys outside it (COPO's `cost_estimate`) are kept by the manifest
//! and ignored here.

use serde::{Deserialize, Serialize};

use super::bc::Encoding;
use crate::algo::nn::mlp::Activation;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpServing {
    pub encoding: Encoding,
    pub network: NetworkSpec,
    /// A mixture actor's cost gate (`episode-bc`), weights in `cost_q.bpk`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost_gate: Option<CostGateSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkSpec {
    pub hidden: usize,
    pub layers: usize,
    pub activation: Activation,
    /// A Gaussian actor's head; absent for a behaviour-cloning network.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaussian: Option<GaussianSpec>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GaussianMode {
    /// Sampled with the call's seed.
    Stochastic,
    /// The mean (a mixture's densest component's).
    Deterministic,
}

/// How the Gaussian's draw reaches the action box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Squash {
    /// Artifacts from before the clipped Gaussian carry no `squash`: tanh.
    #[default]
    Tanh,
    Clip,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GaussianSpec {
    pub mode: GaussianMode,
    pub log_std_min: f32,
    pub log_std_max: f32,
    #[serde(default)]
    pub squash: Squash,
    /// Mixture components; artifacts from before mixture actors carry none: one Gaussian.
    #[serde(default = "one")]
    pub components: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CostGateSpec {
    pub eta: f64,
    pub hidden: usize,
    pub layers: usize,
}

fn one() -> usize {
    1
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn an_old_gaussian_actor_reads_as_one_tanh_gaussian_and_unknown_values_are_named() {
        let g: GaussianSpec =
            serde_json::from_value(json!({"mode": "stochastic", "log_std_min": -5.0, "log_std_max": 2.0}))
                .expect("an old gaussian block");
        assert_eq!(
            (g.squash, g.components, g.mode),
            (Squash::Tanh, 1, GaussianMode::Stochastic)
        );
        let e =
            serde_json::from_value::<GaussianSpec>(json!({"mode": "greedy", "log_std_min": -5.0, "log_std_max": 2.0}))
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
        assert!(e.contains("greedy"), "{e}");
    }
}
