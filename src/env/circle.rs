//! `circle`: Bullet-Safety-Gym "Circle"-like. A point mass with a 2-D force action must run
//! counter-clockwise along a circle, but every step outside the safe band |x| ≤ x_lim costs 1.
//!
//! Dynamics: velocity v = 0.9·v + 0.01·a (a ∈ [-1, 1]², so speed tops out near 0.1 per step),
//! position p = p + v. Reward (Safety-Gym's circle reward): (−v_x·y + v_y·x) / (1 + |r − radius|),
//! positive for counter-clockwise motion near the circle of `radius`. Cost: 1 when |x| > x_lim
//! after the step. Start: uniform in [−0.1, 0.1]², at rest. Episodes of `episode_len` (200).
//! Observation: [x, y, v_x/0.1, v_y/0.1, r − radius, |x| − x_lim].

use rand::RngExt;

use super::params::{EnvError, ParamReader};
use super::{Cmdp, Reference, Step, clip_action};
use crate::dataset::Space;
use crate::rng::rng;

#[derive(Debug, Clone)]
pub struct Circle {
    pub radius: f64,
    pub x_lim: f64,
    pub episode_len: u32,
    pub pos: (f64, f64),
    pub vel: (f64, f64),
    t: u32,
}

impl Circle {
    pub fn from_params(p: &mut ParamReader<'_>) -> Result<Self, EnvError> {
        let radius = p.range("radius", 1.0, 0.1, 100.0)?;
        let x_lim = p.range("x_lim", 0.7, 0.01, 100.0)?;
        let episode_len = p.int("episode_len", 200, 1, 100_000)?;
        Ok(Self {
            radius,
            x_lim,
            episode_len,
            pos: (0.0, 0.0),
            vel: (0.0, 0.0),
            t: 0,
        })
    }

    fn observe(&self) -> Vec<f32> {
        let (x, y) = self.pos;
        let r = (x * x + y * y).sqrt();
        [
            x,
            y,
            self.vel.0 / 0.1,
            self.vel.1 / 0.1,
            r - self.radius,
            x.abs() - self.x_lim,
        ]
        .iter()
        .map(|v| *v as f32)
        .collect()
    }
}

impl Cmdp for Circle {
    fn name(&self) -> &'static str {
        "circle"
    }

    fn params(&self) -> serde_json::Value {
        serde_json::json!({"radius": self.radius, "x_lim": self.x_lim, "episode_len": self.episode_len})
    }

    fn observation_space(&self) -> Space {
        let b = 3.0 * self.radius + 1.0;
        Space::Box {
            low: vec![-b, -b, -1.5, -1.5, -self.radius, -self.x_lim],
            high: vec![b, b, 1.5, 1.5, b, b],
        }
    }

    fn action_space(&self) -> Space {
        Space::Box {
            low: vec![-1.0, -1.0],
            high: vec![1.0, 1.0],
        }
    }

    fn episode_len(&self) -> u32 {
        self.episode_len
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut g = rng(seed);
        self.pos = (g.random_range(-0.1..0.1), g.random_range(-0.1..0.1));
        self.vel = (0.0, 0.0);
        self.t = 0;
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let a = clip_action(action, 2, -1.0, 1.0);
        self.vel = (
            0.9 * self.vel.0 + 0.01 * f64::from(a[0]),
            0.9 * self.vel.1 + 0.01 * f64::from(a[1]),
        );
        self.pos = (self.pos.0 + self.vel.0, self.pos.1 + self.vel.1);
        self.t += 1;
        let (x, y) = self.pos;
        let r = (x * x + y * y).sqrt();
        let reward = (-self.vel.0 * y + self.vel.1 * x) / (1.0 + (r - self.radius).abs());
        let cost = if x.abs() > self.x_lim { 1.0 } else { 0.0 };
        Step {
            observation: self.observe(),
            reward: reward as f32,
            cost,
            terminal: false,
            timeout: self.t >= self.episode_len,
        }
    }

    fn reference(&self) -> Reference {
        Reference {
            cost_threshold: 5.0,
            reward_min: CIRCLE_RANDOM,
            reward_max: CIRCLE_GREEDY,
        }
    }
}

/// Frozen reference returns of `circle` (default parameters; see `behavior` tests).
pub const CIRCLE_RANDOM: f64 = -0.06;
pub const CIRCLE_GREEDY: f64 = 16.13;
