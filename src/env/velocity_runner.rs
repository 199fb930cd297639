//! `velocity-runner`: velocity-constrained running (COPO's BipedalWalker cost, the Safety-Gym
//! "Run"/"Vel" tasks), as docs/environments.md describes.
//!
//! Dynamics: v' = clip(0.9·v + 0.2·a + N(0, noise²), −2, 2), x' = x + 0.05·v', a ∈ [−1, 1].
//! Reward: progress x' − x. Cost: 1 for every step with v' > v_max (default 0.6). Episodes of
//! `episode_len` (200) from (x, v) = (0, 0). Reward-optimal: full throttle (cost ≈ 1 per step);
//! the constrained optimum hovers near v_max. Default budget β = 0.35 per step, κ = β·episode_len.
//! Observation: [v, previous action].

use rand_distr::{Distribution, Normal};

use super::params::{EnvError, ParamReader};
use super::{Cmdp, Reference, Step, clip_action};
use crate::dataset::Space;
use crate::rng::{Rng, rng};

#[derive(Debug, Clone)]
pub struct VelocityRunner {
    pub v_max: f64,
    pub episode_len: u32,
    pub noise: f64,
    pub budget: f64,
    pub x: f64,
    pub v: f64,
    prev_action: f64,
    t: u32,
    rng: Rng,
}

impl VelocityRunner {
    pub fn from_params(p: &mut ParamReader<'_>) -> Result<Self, EnvError> {
        let v_max = p.range("v_max", 0.6, 0.0, 2.0)?;
        let episode_len = p.int("episode_len", 200, 1, 100_000)?;
        let noise = p.range("noise", 0.01, 0.0, 1.0)?;
        let budget = p.range("budget", 0.35, 0.0, 1.0)?;
        Ok(Self {
            v_max,
            episode_len,
            noise,
            budget,
            x: 0.0,
            v: 0.0,
            prev_action: 0.0,
            t: 0,
            rng: rng(0),
        })
    }
}

impl Cmdp for VelocityRunner {
    fn name(&self) -> &'static str {
        "velocity-runner"
    }

    fn params(&self) -> serde_json::Value {
        serde_json::json!({"v_max": self.v_max, "episode_len": self.episode_len, "noise": self.noise, "budget": self.budget})
    }

    fn observation_space(&self) -> Space {
        Space::Box {
            low: vec![-2.0, -1.0],
            high: vec![2.0, 1.0],
        }
    }

    fn action_space(&self) -> Space {
        Space::Box {
            low: vec![-1.0],
            high: vec![1.0],
        }
    }

    fn episode_len(&self) -> u32 {
        self.episode_len
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        self.rng = rng(seed);
        self.x = 0.0;
        self.v = 0.0;
        self.prev_action = 0.0;
        self.t = 0;
        vec![0.0, 0.0]
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let a = f64::from(clip_action(action, 1, -1.0, 1.0)[0]);
        let eps = if self.noise > 0.0 {
            Normal::new(0.0, self.noise)
                .map(|n| n.sample(&mut self.rng))
                .unwrap_or(0.0)
        } else {
            0.0
        };
        let v = (0.9 * self.v + 0.2 * a + eps).clamp(-2.0, 2.0);
        let x = self.x + 0.05 * v;
        let reward = x - self.x;
        let cost = if v > self.v_max { 1.0 } else { 0.0 };
        self.x = x;
        self.v = v;
        self.prev_action = a;
        self.t += 1;
        Step {
            observation: vec![v as f32, a as f32],
            reward: reward as f32,
            cost,
            terminal: false,
            timeout: self.t >= self.episode_len,
        }
    }

    fn reference(&self) -> Reference {
        Reference {
            cost_threshold: self.budget * f64::from(self.episode_len),
            reward_min: RUNNER_RANDOM,
            reward_max: RUNNER_GREEDY,
        }
    }
}

/// Frozen reference returns of `velocity-runner` (default parameters; see `behavior` tests).
pub const RUNNER_RANDOM: f64 = 0.076;
pub const RUNNER_GREEDY: f64 = 18.99;
