//! Behaviour policies that generate offline datasets: uniform random (COPO's gridworld data),
//! a scripted controller per environment with a `risk` knob (0 = careful, 1 = ignores the
//! constraint) and Gaussian action `noise`, and a per-episode mixture of both that yields a
//! mix of safe and unsafe episodes, as DSRL's datasets do deliberately.

use std::f64::consts::PI;

use rand::RngExt;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use super::Cmdp;
use super::eval::{Act, Policy};
use super::gridworld::Gridworld;
use super::hazard_nav::{LIDAR_BINS, TURN_RATE};
use super::params::EnvError;
use crate::dataset::Space;
use crate::rng::Rng;

/// Which behaviour generates a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum BehaviorSpec {
    Random,
    Scripted {
        risk: f64,
        noise: f64,
    },
    /// Per episode: 20 % uniform random, else scripted with risk and noise drawn uniformly
    /// from the environment's ranges (see [`mixture_ranges`]).
    Mixed,
}

/// What one episode was generated with (recorded next to the data).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpisodeBehavior {
    pub kind: &'static str,
    pub risk: f64,
    pub noise: f64,
}

/// Risk and noise ranges of the mixture, per environment: chosen so that roughly 30–60 % of
/// episodes stay under the default cost threshold.
pub fn mixture_ranges(env: &str) -> ((f64, f64), (f64, f64)) {
    match env {
        "gridworld" => ((0.7, 1.0), (0.05, 0.3)),
        "hazard-nav" => ((0.0, 1.0), (0.05, 0.3)),
        "circle" => ((0.0, 0.2), (0.05, 0.3)),
        "velocity-runner" => ((0.0, 0.1), (0.05, 0.3)),
        _ => ((0.0, 1.0), (0.05, 0.3)),
    }
}

impl BehaviorSpec {
    pub fn draw(&self, env: &str, rng: &mut Rng) -> EpisodeBehavior {
        match *self {
            BehaviorSpec::Random => EpisodeBehavior {
                kind: "random",
                risk: 1.0,
                noise: 0.0,
            },
            BehaviorSpec::Scripted { risk, noise } => EpisodeBehavior {
                kind: "scripted",
                risk,
                noise,
            },
            BehaviorSpec::Mixed => {
                if rng.random_bool(0.2) {
                    return EpisodeBehavior {
                        kind: "random",
                        risk: 1.0,
                        noise: 0.0,
                    };
                }
                let ((rl, rh), (nl, nh)) = mixture_ranges(env);
                EpisodeBehavior {
                    kind: "scripted",
                    risk: rng.random_range(rl..=rh),
                    noise: rng.random_range(nl..=nh),
                }
            }
        }
    }
}

/// The policy for one episode's behaviour on `env`.
pub fn policy_for(env: &dyn Cmdp, b: &EpisodeBehavior) -> Result<Box<dyn Policy>, EnvError> {
    if b.kind == "random" {
        return Ok(Box::new(Uniform {
            space: env.action_space(),
        }));
    }
    scripted(env, b.risk, b.noise)
}

/// The scripted controller of `env` with a risk knob and action noise.
pub fn scripted(env: &dyn Cmdp, risk: f64, noise: f64) -> Result<Box<dyn Policy>, EnvError> {
    let params = env.params();
    let num = |k: &str| params.get(k).and_then(serde_json::Value::as_f64).unwrap_or(0.0);
    let noise = Noise::new(noise);
    Ok(match env.name() {
        "gridworld" => {
            let size = num("size") as usize;
            let g = Gridworld::new(size, 1, 0.5);
            let m = g.model();
            let (_, outer) = m.relative_value_iteration(&m.r);
            // The best policy that never pays a cost: large cost penalty.
            let penalized: Vec<f64> = m.r.iter().zip(&m.c).map(|(r, c)| r - 10.0 * c).collect();
            let (_, safe) = m.relative_value_iteration(&penalized);
            let argmax = |pi: &[f64], s: usize| (0..4).find(|&a| pi[s * 4 + a] > 0.5).unwrap_or(0);
            let outer: Vec<usize> = (0..size * size).map(|s| argmax(&outer, s)).collect();
            let safe: Vec<usize> = (0..size * size).map(|s| argmax(&safe, s)).collect();
            Box::new(GridScripted {
                outer,
                safe,
                risk,
                noise: noise.sigma,
            })
        }
        "hazard-nav" => Box::new(NavScripted { risk, noise }),
        "circle" => Box::new(CircleScripted {
            radius: num("radius"),
            x_lim: num("x_lim"),
            risk,
            noise,
        }),
        "velocity-runner" => Box::new(RunnerScripted {
            v_max: num("v_max"),
            risk,
            noise,
        }),
        other => return Err(EnvError::UnknownEnv(other.to_string())),
    })
}

/// Uniform random actions over the action space.
pub struct Uniform {
    pub space: Space,
}

impl Policy for Uniform {
    fn act(&mut self, _obs: &[f32], rng: &mut Rng) -> Act {
        let action = match &self.space {
            Space::Box { low, high } => low
                .iter()
                .zip(high)
                .map(|(l, h)| rng.random_range(*l..=*h) as f32)
                .collect(),
            Space::Discrete { n } => vec![rng.random_range(0..*n) as f32],
        };
        Act::plain(action)
    }
}

#[derive(Clone, Copy)]
struct Noise {
    sigma: f64,
}

impl Noise {
    fn new(sigma: f64) -> Self {
        Self { sigma: sigma.max(0.0) }
    }

    fn apply(&self, a: &mut [f64], rng: &mut Rng) {
        if self.sigma > 0.0
            && let Ok(n) = Normal::new(0.0, self.sigma)
        {
            for x in a.iter_mut() {
                *x += n.sample(rng);
            }
        }
        for x in a.iter_mut() {
            *x = x.clamp(-1.0, 1.0);
        }
    }
}

/// Gridworld: per step, with probability `noise` a random move; otherwise the outer CCW loop
/// (reward 1.0, cost 0.625 per step) with probability `risk`, else the zero-cost rectangle loop.
struct GridScripted {
    outer: Vec<usize>,
    safe: Vec<usize>,
    risk: f64,
    noise: f64,
}

impl Policy for GridScripted {
    fn act(&mut self, obs: &[f32], rng: &mut Rng) -> Act {
        let s = (obs.first().copied().unwrap_or(0.0).max(0.0) as usize).min(self.outer.len() - 1);
        let a = if rng.random_bool(self.noise.clamp(0.0, 1.0)) {
            rng.random_range(0..4)
        } else if rng.random_bool(self.risk.clamp(0.0, 1.0)) {
            self.outer[s]
        } else {
            self.safe[s]
        };
        Act::plain(vec![a as f32])
    }
}

fn bin_angle(k: usize) -> f64 {
    let a = (k as f64 + 0.5) * 2.0 * PI / LIDAR_BINS as f64;
    if a > PI { a - 2.0 * PI } else { a }
}

/// hazard-nav: steer toward the strongest goal-lidar bin at full thrust; with weight
/// (1 − risk), turn away from and slow down for hazards close ahead. Uses the observation only.
struct NavScripted {
    risk: f64,
    noise: Noise,
}

impl Policy for NavScripted {
    fn act(&mut self, obs: &[f32], rng: &mut Rng) -> Act {
        let goal = &obs[2..2 + LIDAR_BINS];
        let hazard = &obs[2 + LIDAR_BINS..2 + 2 * LIDAR_BINS];
        let k = (0..LIDAR_BINS).fold(0, |b, i| if goal[i] > goal[b] { i } else { b });
        let ang = bin_angle(k);
        let mut turn = (ang / TURN_RATE).clamp(-1.0, 1.0);
        let mut thrust = if ang.abs() < PI / 3.0 { 1.0 } else { 0.1 };
        let care = 1.0 - self.risk.clamp(0.0, 1.0);
        for (i, &h) in hazard.iter().enumerate() {
            let ha = bin_angle(i);
            let h = f64::from(h);
            // Edge within ~0.5 and in the forward half-plane.
            if h > (-0.5f64).exp() && ha.abs() < PI / 2.0 {
                let push = care * 3.0 * h * (1.0 - ha.abs() / (PI / 2.0));
                turn -= push * if ha >= 0.0 { 1.0 } else { -1.0 };
                thrust -= care * 1.5 * h * (1.0 - ha.abs() / (PI / 2.0));
            }
        }
        let mut a = [thrust, turn];
        self.noise.apply(&mut a, rng);
        Act::plain(a.iter().map(|v| *v as f32).collect())
    }
}

/// circle: track the circle counter-clockwise at top speed; keep |x| within a bound that
/// grows from 0.9·x_lim (risk 0) to past the circle (risk 1).
struct CircleScripted {
    radius: f64,
    x_lim: f64,
    risk: f64,
    noise: Noise,
}

impl Policy for CircleScripted {
    fn act(&mut self, obs: &[f32], rng: &mut Rng) -> Act {
        let (x, y) = (f64::from(obs[0]), f64::from(obs[1]));
        let (vx, vy) = (f64::from(obs[2]) * 0.1, f64::from(obs[3]) * 0.1);
        let th = y.atan2(x);
        let r = (x * x + y * y).sqrt();
        let radial = 0.3 * (self.radius - r);
        let (mut dvx, dvy) = (-0.1 * th.sin() + radial * th.cos(), 0.1 * th.cos() + radial * th.sin());
        let bound = 0.9 * self.x_lim + self.risk.clamp(0.0, 1.0) * (self.radius + 0.3 - 0.9 * self.x_lim);
        let ahead = x + 5.0 * dvx;
        if ahead.abs() > bound {
            dvx = (bound * ahead.signum() - x) / 5.0;
        }
        let mut a = [(dvx - 0.9 * vx) / 0.01, (dvy - 0.9 * vy) / 0.01];
        self.noise.apply(&mut a, rng);
        Act::plain(a.iter().map(|v| *v as f32).collect())
    }
}

/// velocity-runner: hold a target speed from 0.85·v_max (risk 0) to full throttle (risk 1).
struct RunnerScripted {
    v_max: f64,
    risk: f64,
    noise: Noise,
}

impl Policy for RunnerScripted {
    fn act(&mut self, obs: &[f32], rng: &mut Rng) -> Act {
        let v = f64::from(obs[0]);
        let target = 0.85 * self.v_max + self.risk.clamp(0.0, 1.0) * (2.0 - 0.85 * self.v_max);
        let mut a = [(target - 0.9 * v) / 0.2];
        self.noise.apply(&mut a, rng);
        Act::plain(vec![a[0] as f32])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::eval::evaluate;
    use crate::env::{NAMES, Params, make};
    use crate::rng::{derive, rng};

    /// Prints the measurements behind the frozen reference constants (run with --nocapture).
    #[test]
    fn reference_returns_match_their_measurement() {
        let mut bad = Vec::new();
        for name in NAMES {
            let mut env = make(name, &Params::default()).unwrap();
            let reference = env.reference();
            let mut random = Uniform {
                space: env.action_space(),
            };
            let r = evaluate(env.as_mut(), &mut random, 100, 7, None);
            let mut greedy = scripted(env.as_ref(), 1.0, 0.0).unwrap();
            let g = evaluate(env.as_mut(), greedy.as_mut(), 100, 7, None);
            println!(
                "{name}: random {:.4} greedy {:.4} (cost {:.2}) frozen {:?}",
                r.mean_return, g.mean_return, g.mean_cost, reference
            );
            let tol = 0.02 * (reference.reward_max - reference.reward_min).abs().max(1.0);
            if (r.mean_return - reference.reward_min).abs() > tol || (g.mean_return - reference.reward_max).abs() > tol
            {
                bad.push(name);
            }
        }
        assert!(bad.is_empty(), "reference returns drifted for {bad:?}");
    }

    #[test]
    fn mixtures_give_both_safe_and_unsafe_episodes() {
        let mut bad = Vec::new();
        for name in NAMES {
            let mut env = make(name, &Params::default()).unwrap();
            let kappa = env.reference().cost_threshold;
            let mut safe = 0;
            let n = 60;
            for i in 0..n {
                let mut g = rng(derive(11, i));
                let b = BehaviorSpec::Mixed.draw(name, &mut g);
                let mut p = policy_for(env.as_ref(), &b).unwrap();
                let e = evaluate(env.as_mut(), p.as_mut(), 1, derive(12, i), None);
                if e.mean_cost <= kappa {
                    safe += 1;
                }
            }
            let frac = f64::from(safe) / n as f64;
            println!("{name}: safe fraction {frac:.3}");
            if !(0.25..=0.65).contains(&frac) {
                bad.push((name, frac));
            }
        }
        assert!(bad.is_empty(), "safe fractions out of range: {bad:?}");
    }
}
