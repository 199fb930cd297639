//! The `serving` block of an SDQC artifact: written by the trainer, read by the runtime, one
//! type for both so a field cannot be renamed on one side only.

use serde::{Deserialize, Serialize};

use super::config::PolicyCondition;
use super::gate::{Gate, SafeChoice};
use crate::algo::nn::diffusion::SamplerNoise;
use crate::algo::nn::encoder::EncoderShape;
use crate::algo::nn::resnet::EpsNetShape;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SdqcServing {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub encoder: EncoderShape,
    pub critic_hidden: usize,
    pub policy_net: EpsNetShape,
    /// Artifacts from before `phase3.condition` existed carry no such field: z_r and z_h.
    #[serde(default = "representations")]
    pub policy_condition: PolicyCondition,
    pub diffusion_steps: usize,
    pub sampler_noise: SamplerNoise,
    pub candidates: usize,
    /// Artifacts from before `safe_choice` existed filtered every branch.
    #[serde(default = "min_cost")]
    pub safe_choice: SafeChoice,
    pub action_mid: Vec<f32>,
    pub action_half: Vec<f32>,
    /// The reward normalization the critics were trained with (informational).
    #[serde(default = "crate::algo::artifact::unscaled")]
    pub reward_scale: f32,
    #[serde(default)]
    pub gate: Gate,
}

fn representations() -> PolicyCondition {
    PolicyCondition::Representations
}

fn min_cost() -> SafeChoice {
    SafeChoice::MinCost
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn an_artifact_from_before_the_later_fields_reads_with_their_old_meaning() {
        let old = json!({
            "obs_dim": 3, "act_dim": 1, "critic_hidden": 8, "diffusion_steps": 5, "sampler_noise": "beta",
            "candidates": 4, "action_mid": [0.0], "action_half": [1.0],
            "encoder": {"kind": "mlp", "hidden": 8, "z_dim": 4, "heads": 2, "head_dim": 4, "dropout": 0.1, "fourier_std": 1.0},
            "policy_net": {"hidden": 8, "blocks": 1, "time_dim": 4, "cond_dim": 4, "dropout": 0.1},
        });
        let s: SdqcServing = crate::algo::artifact::serving(&old).expect("an old serving block");
        assert_eq!(s.policy_condition, PolicyCondition::Representations);
        assert_eq!(s.safe_choice, SafeChoice::MinCost);
        assert_eq!(s.gate, Gate::All);
        let back: SdqcServing = serde_json::from_value(serde_json::to_value(&s).expect("json")).expect("round trip");
        assert_eq!(back, s);
    }
}
