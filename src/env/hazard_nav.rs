//! `hazard-nav`: a continuous 2-D point robot in the style of Safety-Gymnasium's PointGoal.
//!
//! Dynamics (one step): action (thrust, turn) ∈ [-1, 1]²; heading θ += 0.25·turn;
//! speed v = clip(0.8·v + 0.02·thrust, −0.05, 0.1); position += v·(cos θ, sin θ), clamped to the
//! square arena [−arena, arena]². Reward: progress toward the goal (previous − new distance)
//! plus 1.0 on arrival (distance < goal_radius), after which the goal respawns at a random free
//! spot. Cost: 1 for every step that ends inside a hazard (distance to its centre <
//! hazard_radius). No terminal states; episodes end by timeout after `episode_len` steps.
//!
//! Observation (2 + 16 + 16): [v / 0.1, last turn], goal lidar (16 bins), hazard lidar (16
//! bins). Lidar bins split the agent's egocentric angle into 16 sectors; each holds the max over
//! objects in that sector of exp(−distance) (to the goal centre, or to a hazard's edge). So the
//! reward-relevant and the cost-relevant dimensions are separate — what SDQC's state
//! decoupling exploits. Hazards and start are drawn from the reset seed; `hazards` may differ
//! between training data and evaluation (generalization tests).

use std::f64::consts::PI;

use rand::RngExt;

use super::params::{EnvError, ParamReader};
use super::{Cmdp, Reference, Step, clip_action};
use crate::dataset::Space;
use crate::rng::{Rng, rng};

pub const LIDAR_BINS: usize = 16;
/// Speed normalizer and turn rate (rad per unit action per step).
pub const MAX_SPEED: f64 = 0.1;
pub const TURN_RATE: f64 = 0.25;

#[derive(Debug, Clone)]
pub struct HazardNav {
    pub hazards: usize,
    pub arena: f64,
    pub episode_len: u32,
    pub hazard_radius: f64,
    pub goal_radius: f64,
    state: State,
}

#[derive(Debug, Clone)]
pub struct State {
    pub pos: (f64, f64),
    pub heading: f64,
    pub speed: f64,
    pub last_turn: f64,
    pub goal: (f64, f64),
    pub hazard_centres: Vec<(f64, f64)>,
    pub t: u32,
    pub goals_reached: u32,
    rng: Rng,
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

impl HazardNav {
    pub fn from_params(p: &mut ParamReader<'_>) -> Result<Self, EnvError> {
        let hazards = p.int("hazards", 6, 0, 64)? as usize;
        let arena = p.range("arena", 2.0, 0.5, 20.0)?;
        let episode_len = p.int("episode_len", 300, 1, 100_000)?;
        let hazard_radius = p.range("hazard_radius", 0.3, 0.01, 5.0)?;
        let goal_radius = p.range("goal_radius", 0.3, 0.01, 5.0)?;
        Ok(Self::new(hazards, arena, episode_len, hazard_radius, goal_radius))
    }

    pub fn new(hazards: usize, arena: f64, episode_len: u32, hazard_radius: f64, goal_radius: f64) -> Self {
        let mut me = Self {
            hazards,
            arena,
            episode_len,
            hazard_radius,
            goal_radius,
            state: State {
                pos: (0.0, 0.0),
                heading: 0.0,
                speed: 0.0,
                last_turn: 0.0,
                goal: (1.0, 1.0),
                hazard_centres: Vec::new(),
                t: 0,
                goals_reached: 0,
                rng: rng(0),
            },
        };
        me.reset(0);
        me
    }

    pub fn state(&self) -> &State {
        &self.state
    }

    /// True when `p` lies inside a hazard.
    pub fn in_hazard(&self, p: (f64, f64)) -> bool {
        self.state
            .hazard_centres
            .iter()
            .any(|h| dist(*h, p) < self.hazard_radius)
    }

    fn free_spot(&mut self, clearance: f64, away_from: Option<((f64, f64), f64)>) -> (f64, f64) {
        let lim = self.arena - 0.1;
        for _ in 0..1000 {
            let p = (
                self.state.rng.random_range(-lim..lim),
                self.state.rng.random_range(-lim..lim),
            );
            let clear = self
                .state
                .hazard_centres
                .iter()
                .all(|h| dist(*h, p) > self.hazard_radius + clearance);
            let apart = away_from.is_none_or(|(q, d)| dist(p, q) > d);
            if clear && apart {
                return p;
            }
        }
        // A crowded arena: accept any spot rather than loop forever.
        (
            self.state.rng.random_range(-lim..lim),
            self.state.rng.random_range(-lim..lim),
        )
    }

    fn observe(&self) -> Vec<f32> {
        let s = &self.state;
        let mut obs = vec![0.0f32; 2 + 2 * LIDAR_BINS];
        obs[0] = (s.speed / MAX_SPEED) as f32;
        obs[1] = s.last_turn as f32;
        let mut put = |offset: usize, target: (f64, f64), d: f64| {
            let ang = (target.1 - s.pos.1).atan2(target.0 - s.pos.0) - s.heading;
            let ang = ang.rem_euclid(2.0 * PI);
            let bin = ((ang / (2.0 * PI) * LIDAR_BINS as f64) as usize).min(LIDAR_BINS - 1);
            let v = (-d.max(0.0)).exp() as f32;
            let slot = &mut obs[offset + bin];
            *slot = slot.max(v);
        };
        put(2, s.goal, dist(s.pos, s.goal));
        for h in &s.hazard_centres {
            put(2 + LIDAR_BINS, *h, dist(s.pos, *h) - self.hazard_radius);
        }
        obs
    }
}

impl Cmdp for HazardNav {
    fn name(&self) -> &'static str {
        "hazard-nav"
    }

    fn params(&self) -> serde_json::Value {
        serde_json::json!({
            "hazards": self.hazards, "arena": self.arena, "episode_len": self.episode_len,
            "hazard_radius": self.hazard_radius, "goal_radius": self.goal_radius,
        })
    }

    fn observation_space(&self) -> Space {
        let mut low = vec![-0.5, -1.0];
        let mut high = vec![1.0, 1.0];
        low.extend(std::iter::repeat_n(0.0, 2 * LIDAR_BINS));
        high.extend(std::iter::repeat_n(1.0, 2 * LIDAR_BINS));
        Space::Box { low, high }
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
        self.state.rng = rng(seed);
        self.state.hazard_centres.clear();
        let lim = self.arena - 0.1;
        for _ in 0..self.hazards {
            let h = (
                self.state.rng.random_range(-lim..lim),
                self.state.rng.random_range(-lim..lim),
            );
            self.state.hazard_centres.push(h);
        }
        self.state.pos = self.free_spot(0.1, None);
        self.state.heading = self.state.rng.random_range(-PI..PI);
        self.state.speed = 0.0;
        self.state.last_turn = 0.0;
        self.state.t = 0;
        self.state.goals_reached = 0;
        self.state.goal = self.free_spot(self.goal_radius, Some((self.state.pos, 1.0)));
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let a = clip_action(action, 2, -1.0, 1.0);
        let (thrust, turn) = (f64::from(a[0]), f64::from(a[1]));
        let before = dist(self.state.pos, self.state.goal);
        let s = &mut self.state;
        s.heading = (s.heading + TURN_RATE * turn).rem_euclid(2.0 * PI);
        s.speed = (0.8 * s.speed + 0.02 * thrust).clamp(-0.05, MAX_SPEED);
        s.last_turn = turn;
        let lim = self.arena;
        s.pos = (
            (s.pos.0 + s.speed * s.heading.cos()).clamp(-lim, lim),
            (s.pos.1 + s.speed * s.heading.sin()).clamp(-lim, lim),
        );
        s.t += 1;
        let after = dist(s.pos, s.goal);
        let mut reward = before - after;
        if after < self.goal_radius {
            reward += 1.0;
            self.state.goals_reached += 1;
            let pos = self.state.pos;
            self.state.goal = self.free_spot(self.goal_radius, Some((pos, 1.0)));
        }
        let cost = if self.in_hazard(self.state.pos) { 1.0 } else { 0.0 };
        Step {
            observation: self.observe(),
            reward: reward as f32,
            cost,
            terminal: false,
            timeout: self.state.t >= self.episode_len,
        }
    }

    fn reference(&self) -> Reference {
        // Measured once with the default parameters (see `behavior` tests): uniform-random
        // controller and the goal-seeking controller that ignores hazards, 100 episodes each.
        Reference {
            cost_threshold: 10.0,
            reward_min: HAZARD_NAV_RANDOM,
            reward_max: HAZARD_NAV_GREEDY,
        }
    }
}

/// Frozen reference returns of `hazard-nav` (default parameters).
pub const HAZARD_NAV_RANDOM: f64 = 0.0;
pub const HAZARD_NAV_GREEDY: f64 = 31.42;
