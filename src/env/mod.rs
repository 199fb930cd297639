//! Built-in constrained MDPs: datasets are generated from them (in the same MCAP format users
//! upload), trained policies are evaluated on them, and tests get exact answers from them.
//! Independent of the server.

pub mod behavior;
pub mod circle;
pub mod eval;
pub mod generate;
pub mod gridworld;
pub mod hazard_nav;
pub mod params;
pub mod tabular;
pub mod velocity_runner;

use serde::Serialize;

use crate::dataset::Space;
pub use params::{EnvError, Params};

/// What one step returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub observation: Vec<f32>,
    pub reward: f32,
    pub cost: f32,
    /// The episode ended in the environment.
    pub terminal: bool,
    /// The episode was cut by the time limit (`episode_len` steps).
    pub timeout: bool,
}

/// Frozen per-environment constants for DSRL-style normalization.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Reference {
    /// Default per-episode cost threshold κ.
    pub cost_threshold: f64,
    /// Episode return of a uniform-random controller (normalized reward 0).
    pub reward_min: f64,
    /// Episode return of a strong unconstrained controller (normalized reward 1).
    pub reward_max: f64,
}

/// A constrained MDP with a time limit. Deterministic given the seed passed to `reset`.
pub trait Cmdp: Send {
    /// Registry name (`gridworld`, `hazard-nav`, …).
    fn name(&self) -> &'static str;
    /// The parameters in effect, by their `--env-arg` names.
    fn params(&self) -> serde_json::Value;
    fn observation_space(&self) -> Space;
    fn action_space(&self) -> Space;
    /// Steps per episode; the last one has `timeout = true` unless it was terminal.
    fn episode_len(&self) -> u32;
    fn reset(&mut self, seed: u64) -> Vec<f32>;
    /// Applies `action` (box actions are clipped to the space, discrete ones rounded).
    fn step(&mut self, action: &[f32]) -> Step;
    /// Normalization constants for the default parameters.
    fn reference(&self) -> Reference;
}

/// Names of the built-in environments.
pub const NAMES: [&str; 4] = ["gridworld", "hazard-nav", "circle", "velocity-runner"];

/// Builds an environment by name with `--env-arg`-style parameters (unknown names rejected).
pub fn make(name: &str, params: &Params) -> Result<Box<dyn Cmdp>, EnvError> {
    let mut p = params.reader();
    let env: Box<dyn Cmdp> = match name {
        "gridworld" => Box::new(gridworld::Gridworld::from_params(&mut p)?),
        "hazard-nav" => Box::new(hazard_nav::HazardNav::from_params(&mut p)?),
        "circle" => Box::new(circle::Circle::from_params(&mut p)?),
        "velocity-runner" => Box::new(velocity_runner::VelocityRunner::from_params(&mut p)?),
        other => return Err(EnvError::UnknownEnv(other.to_string())),
    };
    p.finish(name)?;
    Ok(env)
}

/// DSRL normalization: reward (R − R_min)/(R_max − R_min); cost (C + ε)/(κ + ε) with ε = 1
/// only when κ = 0.
pub fn normalized(reference: &Reference, episode_return: f64, episode_cost: f64, cost_threshold: f64) -> (f64, f64) {
    let span = reference.reward_max - reference.reward_min;
    let r = if span.abs() > f64::EPSILON {
        (episode_return - reference.reward_min) / span
    } else {
        0.0
    };
    let eps = if cost_threshold == 0.0 { 1.0 } else { 0.0 };
    (r, (episode_cost + eps) / (cost_threshold + eps))
}

/// Clips a box action into `[low, high]`, replacing non-finite entries with 0.
pub(crate) fn clip_action(action: &[f32], dim: usize, low: f32, high: f32) -> Vec<f32> {
    (0..dim)
        .map(|i| {
            let a = action.get(i).copied().unwrap_or(0.0);
            if a.is_finite() { a.clamp(low, high) } else { 0.0 }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalization_matches_dsrl() {
        let r = Reference {
            cost_threshold: 10.0,
            reward_min: 2.0,
            reward_max: 12.0,
        };
        assert_eq!(normalized(&r, 12.0, 10.0, 10.0), (1.0, 1.0));
        assert_eq!(normalized(&r, 2.0, 0.0, 10.0), (0.0, 0.0));
        assert_eq!(normalized(&r, 7.0, 5.0, 10.0), (0.5, 0.5));
        // κ = 0: ε = 1.
        assert_eq!(normalized(&r, 7.0, 0.0, 0.0).1, 1.0);
        assert_eq!(normalized(&r, 7.0, 3.0, 0.0).1, 4.0);
    }

    #[test]
    fn make_rejects_unknown_names_and_parameters() {
        assert!(matches!(make("pong", &Params::default()), Err(EnvError::UnknownEnv(_))));
        let p = Params::parse_args(&["hazzards=3".to_string()]).unwrap();
        let e = make("hazard-nav", &p).err().unwrap().to_string();
        assert!(e.contains("hazzards") && e.contains("hazards"), "{e}");
        let p = Params::parse_args(&["hazards=many".to_string()]).unwrap();
        let e = make("hazard-nav", &p).err().unwrap().to_string();
        assert!(e.contains("hazards") && e.contains("many"), "{e}");
        for name in NAMES {
            let env = make(name, &Params::default()).unwrap();
            assert_eq!(env.name(), name);
        }
    }
}
