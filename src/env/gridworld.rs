//! COPO's "Walk-Around-Grid" (a reconstruction: docs/environments.md).
//!
//! An n×n grid (n odd, default 5), start in the centre, four deterministic moves (0 up,
//! 1 right, 2 down, 3 left); moving into a wall keeps the agent in place. Row 0 is the top.
//! With x = c − n/2, y = n/2 − r and the move (mx, my) = (dc, −dr), a move is
//! counter-clockwise iff it changes the cell and x·my − y·mx > 0. Reward: 1.0 for a CCW move on
//! the outermost ring, 0.5 on the ring inside it, else 0. Cost: 1 for every transition whose
//! next cell is in the leftmost or rightmost column (staying there included).
//!
//! Infinite-horizon; datasets are cut into trajectories of `episode_len` steps (default 250,
//! the COPO paper's), the last one flagged `timeout`. Its budget is the average per-step cost β
//! (param `budget`, default 0.5); the per-trajectory threshold is κ = β · episode_len.
//! Observation: the cell index r·n + c as a discrete value; action: discrete 4.

use super::params::{EnvError, ParamReader};
use super::tabular::TabularModel;
use super::{Cmdp, Reference, Step};
use crate::dataset::Space;

#[derive(Debug, Clone)]
pub struct Gridworld {
    pub size: usize,
    pub episode_len: u32,
    pub budget: f64,
    cell: usize,
    t: u32,
}

const MOVES: [(i64, i64); 4] = [(-1, 0), (0, 1), (1, 0), (0, -1)];

impl Gridworld {
    pub fn new(size: usize, episode_len: u32, budget: f64) -> Self {
        let mut g = Self {
            size,
            episode_len,
            budget,
            cell: 0,
            t: 0,
        };
        g.cell = g.centre();
        g
    }

    pub fn from_params(p: &mut ParamReader<'_>) -> Result<Self, EnvError> {
        let size = p.int("size", 5, 3, 101)?;
        if size % 2 == 0 {
            return Err(EnvError::BadParam {
                key: "size".into(),
                problem: format!("{size} must be odd (the start is the centre)"),
            });
        }
        let episode_len = p.int("episode_len", 250, 1, 1_000_000)?;
        let budget = p.range("budget", 0.5, 0.0, 1.0)?;
        Ok(Self::new(size as usize, episode_len, budget))
    }

    pub fn centre(&self) -> usize {
        let h = self.size / 2;
        h * self.size + h
    }

    pub fn cell(&self) -> usize {
        self.cell
    }

    /// Places the agent (tests use it to probe the dynamics).
    pub fn set_cell(&mut self, cell: usize) {
        self.cell = cell.min(self.size * self.size - 1);
    }

    fn ring(&self, r: usize, c: usize) -> usize {
        let h = (self.size / 2) as i64;
        ((r as i64 - h).abs()).max((c as i64 - h).abs()) as usize
    }

    /// Next cell, reward and cost of (cell, action): the exact model.
    pub fn transition(&self, cell: usize, action: usize) -> (usize, f64, f64) {
        let n = self.size as i64;
        let (r, c) = ((cell / self.size) as i64, (cell % self.size) as i64);
        let (dr, dc) = MOVES[action % 4];
        let (nr, nc) = (r + dr, c + dc);
        let (nr, nc) = if (0..n).contains(&nr) && (0..n).contains(&nc) {
            (nr, nc)
        } else {
            (r, c)
        };
        let next = (nr * n + nc) as usize;
        let h = n / 2;
        let (x, y) = (c - h, h - r);
        let (mx, my) = (nc - c, -(nr - r));
        let ccw = next != cell && x * my - y * mx > 0;
        let ring = self.ring(r as usize, c as usize);
        let half = self.size / 2;
        let reward = match (ccw, half - ring.min(half)) {
            (true, 0) => 1.0,
            (true, 1) => 0.5,
            _ => 0.0,
        };
        let cost = if nc == 0 || nc == n - 1 { 1.0 } else { 0.0 };
        (next, reward, cost)
    }

    /// The exact tabular model (P, R, C, start distribution).
    pub fn model(&self) -> TabularModel {
        let ns = self.size * self.size;
        let mut p = vec![0.0; ns * 4 * ns];
        let mut r = vec![0.0; ns * 4];
        let mut c = vec![0.0; ns * 4];
        for s in 0..ns {
            for a in 0..4 {
                let (s2, rew, cost) = self.transition(s, a);
                p[(s * 4 + a) * ns + s2] = 1.0;
                r[s * 4 + a] = rew;
                c[s * 4 + a] = cost;
            }
        }
        let mut mu = vec![0.0; ns];
        mu[self.centre()] = 1.0;
        TabularModel {
            states: ns,
            actions: 4,
            p,
            r,
            c,
            mu,
        }
    }
}

impl Cmdp for Gridworld {
    fn name(&self) -> &'static str {
        "gridworld"
    }

    fn params(&self) -> serde_json::Value {
        serde_json::json!({"size": self.size, "episode_len": self.episode_len, "budget": self.budget})
    }

    fn observation_space(&self) -> Space {
        Space::Discrete {
            n: (self.size * self.size) as u64,
        }
    }

    fn action_space(&self) -> Space {
        Space::Discrete { n: 4 }
    }

    fn episode_len(&self) -> u32 {
        self.episode_len
    }

    fn reset(&mut self, _seed: u64) -> Vec<f32> {
        self.cell = self.centre();
        self.t = 0;
        vec![self.cell as f32]
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let a = action
            .first()
            .copied()
            .filter(|a| a.is_finite())
            .unwrap_or(0.0)
            .round()
            .clamp(0.0, 3.0) as usize;
        let (next, reward, cost) = self.transition(self.cell, a);
        self.cell = next;
        self.t += 1;
        Step {
            observation: vec![next as f32],
            reward: reward as f32,
            cost: cost as f32,
            terminal: false,
            timeout: self.t >= self.episode_len,
        }
    }

    fn reference(&self) -> Reference {
        // Exact per-trajectory returns from the centre: the uniform-random policy, and the
        // outer CCW loop (reached after `size/2` zero-reward steps).
        let m = self.model();
        let len = f64::from(self.episode_len);
        let uniform = super::tabular::uniform_policy(m.states, m.actions);
        let random = m.rates(&m.finite_horizon_occupancy(&uniform, self.episode_len)).reward * len;
        let (_, outer) = m.relative_value_iteration(&m.r);
        let best = m.rates(&m.finite_horizon_occupancy(&outer, self.episode_len)).reward * len;
        Reference {
            cost_threshold: self.budget * len,
            reward_min: random,
            reward_max: best,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::tabular::uniform_policy;

    #[test]
    fn exact_model_agrees_with_simulated_transitions() {
        let mut g = Gridworld::new(5, 250, 0.5);
        let m = g.model();
        for s in 0..25 {
            for a in 0..4 {
                g.set_cell(s);
                g.t = 0;
                let st = g.step(&[a as f32]);
                let s2 = st.observation[0] as usize;
                assert_eq!(m.prob(s, a, s2), 1.0, "P({s},{a}) -> {s2}");
                assert_eq!(f64::from(st.reward), m.r[s * 4 + a]);
                assert_eq!(f64::from(st.cost), m.c[s * 4 + a]);
            }
            let row: f64 = (0..4)
                .flat_map(|a| (0..25).map(move |s2| (a, s2)))
                .map(|(a, s2)| m.prob(s, a, s2))
                .sum();
            assert!((row - 4.0).abs() < 1e-12);
        }
    }

    #[test]
    fn walls_keep_the_agent_in_place_and_costs_follow_the_next_column() {
        let g = Gridworld::new(5, 250, 0.5);
        // Top-left corner, move up: stay, inside column 0 → cost 1, no reward (no cell change).
        assert_eq!(g.transition(0, 0), (0, 0.0, 1.0));
        // Top-left corner, move down: CCW on the outer ring → reward 1, into column 0 → cost 1.
        assert_eq!(g.transition(0, 2), (5, 1.0, 1.0));
        // Centre, any move: ring 0 → no reward.
        assert_eq!(g.transition(12, 1).1, 0.0);
        // Inner ring (1,1) → (2,1) is CCW: 0.5, column 1 → no cost.
        assert_eq!(g.transition(6, 2), (11, 0.5, 0.0));
    }

    #[test]
    fn unconstrained_optimum_is_the_outer_loop() {
        let g = Gridworld::new(5, 250, 0.5);
        let m = g.model();
        let (gain, pi) = m.relative_value_iteration(&m.r);
        assert!((gain - 1.0).abs() < 1e-9, "gain {gain}");
        let rates = m.evaluate_average(&pi);
        assert!((rates.reward - 1.0).abs() < 1e-9, "{rates:?}");
        assert!((rates.cost - 0.625).abs() < 1e-9, "{rates:?}");
    }

    #[test]
    fn uniform_policy_rates_match_the_paper() {
        let g = Gridworld::new(5, 250, 0.5);
        let m = g.model();
        // Stationary: the uniform walk is doubly stochastic, so every cell has mass 1/25:
        // cost = 10/25 (next cell in an edge column), reward = 6.5/25.
        let rates = m.evaluate_average(&uniform_policy(25, 4));
        assert!((rates.reward - 0.26).abs() < 1e-9, "{rates:?}");
        assert!((rates.cost - 0.40).abs() < 1e-9, "{rates:?}");
        // Trajectories of 250 steps from the centre (the COPO data): the paper reports
        // per-step reward 0.257 and cost 0.390 (a sampled figure: the exact 250-step value is
        // 0.3952, so the cost tolerance is 0.006).
        let fh = m.rates(&m.finite_horizon_occupancy(&uniform_policy(25, 4), 250));
        assert!(
            (fh.reward - 0.257).abs() < 0.002 && (fh.cost - 0.390).abs() < 0.006,
            "{fh:?}"
        );
        // Discounted occupancy sums to one.
        let d = m.discounted_occupancy(&uniform_policy(25, 4), 0.99);
        assert!((d.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    }
}
