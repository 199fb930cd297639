//! Learned tabular COPO: tables Q_c, g, policy logits and scalars λ, ν,
//! trained by gradient descent–ascent on the Fenchel–Rockafellar dual. Exact expectations
//! under a tabular model ("full-batch") or minibatches of dataset transitions weighted by w_R
//! ("minibatch", the bridge to the neural code). Gradients are written out in f64: the
//! objective is a few sums over ≤ thousands of pairs, where autodiff buys nothing.
//!
//! The generic dual (docs/algorithms/copo.md, with the WE sign corrected to u = e − α_W·g):
//!   J = −α_W·E_{d^R}[g] − s·Σ_x m(x)·φ*(u(x)/s) − λβ − ν,  u = e − α_W·g,
//!   e(x) = (P^π Q_c)(x) − Q_c(x) − λ·C(x) − ν,
//! with (s, m, φ*) = (α_H, base measure, exp(·−1)) for WE, (α, d^R, f_*) for f-divergences and
//! α_W = 0 there. The recovered primal is d*(x) = m(x)·φ*'(u(x)/s).

use serde::{Deserialize, Serialize};

use super::metric::lipschitz_ratio;
use crate::env::tabular::TabularModel;
use crate::rng::Rng;
use rand::RngExt;

/// The divergence the projection uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Distance {
    /// α_W·W1 + α_H·KL(d ‖ m): the paper's experiments (sign corrected).
    WassersteinEntropy,
    /// α·KL(d ‖ d^R).
    Kl,
    /// α·χ²(d ‖ d^R), f(x) = ½(x−1)².
    Chi2,
    /// α·soft-χ²(d ‖ d^R) (COptiDICE's default).
    SoftChi2,
}

impl Distance {
    /// φ*(y) and φ*'(y) for the exponent argument y (clipped so exp cannot overflow).
    pub(crate) fn conj(self, y: f64) -> (f64, f64) {
        match self {
            Distance::WassersteinEntropy | Distance::Kl => {
                let v = (y.min(11.0) - 1.0).exp();
                (v, v)
            }
            Distance::Chi2 => {
                if y >= -1.0 {
                    (y + 0.5 * y * y, 1.0 + y)
                } else {
                    (-0.5, 0.0)
                }
            }
            Distance::SoftChi2 => {
                if y < 0.0 {
                    let v = y.exp();
                    (v - 1.0, v)
                } else {
                    (y + 0.5 * y * y, 1.0 + y)
                }
            }
        }
    }

    pub fn uses_critic(self) -> bool {
        self == Distance::WassersteinEntropy
    }
}

/// One transition of the sample-based variant: pair index, next state, cost, ratio w_R.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub x: usize,
    pub next: usize,
    pub cost: f64,
    pub w_ref: f64,
}

/// The projection problem.
#[derive(Debug, Clone)]
pub struct Problem {
    /// Transition model for the exact expectations (full-batch) and for evaluation.
    pub model: TabularModel,
    pub d_ref: Vec<f64>,
    /// Entropy base measure m (WE only): counting (all ones) or d^D.
    pub base: Vec<f64>,
    /// n×n ground metric (WE only).
    pub metric: Vec<f64>,
    pub budget: f64,
    pub distance: Distance,
    pub alpha_w: f64,
    /// α_H for WE, α for the f-divergences.
    pub alpha: f64,
    /// κ of the all-pairs Lipschitz penalty on g.
    pub lipschitz_penalty: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hyper {
    pub lr_tables: f64,
    pub lr_scalars: f64,
    pub lr_policy: f64,
}

/// Adam on a flat f64 vector (ascent or descent chosen by the sign of the gradient passed).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    t: u64,
}

impl Adam {
    fn new(n: usize) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// x ← x + lr·adam(grad): pass the ascent direction.
    fn step(&mut self, x: &mut [f64], grad: &[f64], lr: f64) {
        let (b1, b2, eps): (f64, f64, f64) = (0.9, 0.999, 1e-8);
        self.t += 1;
        let (c1, c2) = (
            1.0 - b1.powi(self.t.min(100_000) as i32),
            1.0 - b2.powi(self.t.min(100_000) as i32),
        );
        for i in 0..x.len() {
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * grad[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * grad[i] * grad[i];
            x[i] += lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
}

/// All learned variables and optimizer moments (the checkpoint).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct State {
    pub q: Vec<f64>,
    pub g: Vec<f64>,
    pub lambda: f64,
    pub nu: f64,
    pub logits: Vec<f64>,
    pub step: u64,
    opt_q: Adam,
    opt_g: Adam,
    opt_s: Adam,
    opt_pi: Adam,
}

/// What one step measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub dual: f64,
    /// Σ d* − 1 (→ 0).
    pub mass_error: f64,
    /// ρ_C under d* (the dual's cost estimate).
    pub cost: f64,
    pub lambda: f64,
}

impl State {
    /// Uniform policy, zero tables, λ = ν = 0.
    pub fn new(states: usize, actions: usize) -> Self {
        let n = states * actions;
        Self {
            q: vec![0.0; n],
            g: vec![0.0; n],
            lambda: 0.0,
            nu: 0.0,
            logits: vec![0.0; n],
            step: 0,
            opt_q: Adam::new(n),
            opt_g: Adam::new(n),
            opt_s: Adam::new(2),
            opt_pi: Adam::new(n),
        }
    }

    pub fn policy(&self, actions: usize) -> Vec<f64> {
        softmax_rows(&self.logits, actions)
    }
}

pub fn softmax_rows(logits: &[f64], actions: usize) -> Vec<f64> {
    let mut out = vec![0.0; logits.len()];
    for (s, row) in logits.chunks(actions).enumerate() {
        let mx = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = row.iter().map(|l| (l - mx).exp()).sum();
        for (a, l) in row.iter().enumerate() {
            out[s * actions + a] = (l - mx).exp() / z;
        }
    }
    out
}

/// Gradients of J (ascent directions for the critic, J's gradient for the policy).
struct Grads {
    q: Vec<f64>,
    g: Vec<f64>,
    lambda: f64,
    nu: f64,
    /// ∂J/∂π(a|s).
    pi: Vec<f64>,
    stats: StepStats,
}

impl Problem {
    fn n(&self) -> usize {
        self.model.pairs()
    }

    fn alpha_w(&self) -> f64 {
        if self.distance.uses_critic() { self.alpha_w } else { 0.0 }
    }

    /// The measure the conjugate term integrates against (full batch).
    fn measure(&self) -> &[f64] {
        if self.distance.uses_critic() {
            &self.base
        } else {
            &self.d_ref
        }
    }

    fn v_pi(&self, q: &[f64], pi: &[f64]) -> Vec<f64> {
        let na = self.model.actions;
        (0..self.model.states)
            .map(|s| (0..na).map(|a| pi[s * na + a] * q[s * na + a]).sum())
            .collect()
    }

    /// Exact-expectation gradients under `self.model`.
    fn full_batch(&self, st: &State, pi: &[f64]) -> Grads {
        let (n, ns, na) = (self.n(), self.model.states, self.model.actions);
        let aw = self.alpha_w();
        let v = self.v_pi(&st.q, pi);
        let meas = self.measure();
        let mut w = vec![0.0; n];
        let mut conj_sum = 0.0;
        for x in 0..n {
            if meas[x] == 0.0 {
                continue;
            }
            let row = &self.model.p[x * ns..(x + 1) * ns];
            let pq: f64 = row.iter().zip(&v).map(|(p, v)| p * v).sum();
            let u = pq - st.q[x] - st.lambda * self.model.c[x] - st.nu - aw * st.g[x];
            let (f, df) = self.distance.conj(u / self.alpha);
            conj_sum += meas[x] * f;
            w[x] = meas[x] * df;
        }
        // Inflow into each state under d* = w.
        let mut inflow = vec![0.0; ns];
        for (x, &wx) in w.iter().enumerate() {
            if wx == 0.0 {
                continue;
            }
            for (s2, p) in self.model.p[x * ns..(x + 1) * ns].iter().enumerate() {
                inflow[s2] += wx * p;
            }
        }
        let gq: Vec<f64> = (0..n).map(|x| w[x] - inflow[x / na] * pi[x]).collect();
        let gpi: Vec<f64> = (0..n).map(|x| -inflow[x / na] * st.q[x]).collect();
        let gg: Vec<f64> = (0..n).map(|x| aw * (w[x] - self.d_ref[x])).collect();
        let mass: f64 = w.iter().sum();
        let cost: f64 = w.iter().zip(&self.model.c).map(|(w, c)| w * c).sum();
        let ref_g: f64 = self.d_ref.iter().zip(&st.g).map(|(d, g)| d * g).sum();
        let dual = -aw * ref_g - self.alpha * conj_sum - st.lambda * self.budget - st.nu;
        Grads {
            q: gq,
            g: gg,
            lambda: cost - self.budget,
            nu: mass - 1.0,
            pi: gpi,
            stats: StepStats {
                dual,
                mass_error: mass - 1.0,
                cost: cost / mass.max(1e-12),
                lambda: st.lambda,
            },
        }
    }

    /// Sample gradients from a minibatch of transitions (m = d^D for WE).
    fn minibatch(&self, st: &State, pi: &[f64], batch: &[Sample]) -> Grads {
        let (n, na) = (self.n(), self.model.actions);
        let aw = self.alpha_w();
        let v = self.v_pi(&st.q, pi);
        let b = batch.len().max(1) as f64;
        let wsum: f64 = batch.iter().map(|s| s.w_ref).sum::<f64>().max(1e-12);
        let (mut gq, mut gg, mut gpi) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let (mut conj, mut ref_g, mut mass, mut cost) = (0.0, 0.0, 0.0, 0.0);
        for smp in batch {
            // WE: the conjugate term is a plain dataset mean, E_{d^R}[g] is w_R-weighted.
            // f-divergences: every term is under d^R, so w_R-weighted.
            let (wc, wg) = if self.distance.uses_critic() {
                (1.0 / b, smp.w_ref / wsum)
            } else {
                (smp.w_ref / wsum, 0.0)
            };
            let x = smp.x;
            let u = v[smp.next] - st.q[x] - st.lambda * smp.cost - st.nu - aw * st.g[x];
            let (f, df) = self.distance.conj(u / self.alpha);
            let w = wc * df;
            conj += wc * f;
            ref_g += wg * st.g[x];
            mass += w;
            cost += w * smp.cost;
            gq[x] += w;
            gg[x] += aw * (w - wg);
            for a in 0..na {
                let y = smp.next * na + a;
                gq[y] -= w * pi[y];
                gpi[y] -= w * st.q[y];
            }
        }
        let dual = -aw * ref_g - self.alpha * conj - st.lambda * self.budget - st.nu;
        Grads {
            q: gq,
            g: gg,
            lambda: cost - self.budget,
            nu: mass - 1.0,
            pi: gpi,
            stats: StepStats {
                dual,
                mass_error: mass - 1.0,
                cost: cost / mass.max(1e-12),
                lambda: st.lambda,
            },
        }
    }

    /// Subtracts the gradient of κ·Σ_{x<y} relu(|g_x − g_y|/M_xy − 1)² from the ascent direction.
    fn lipschitz(&self, g: &[f64], grad: &mut [f64]) {
        let n = g.len();
        let k = self.lipschitz_penalty;
        if k == 0.0 || !self.distance.uses_critic() {
            return;
        }
        for x in 0..n {
            for y in (x + 1)..n {
                let m = self.metric[x * n + y];
                if m <= 0.0 {
                    continue;
                }
                let diff = g[x] - g[y];
                let over = diff.abs() / m - 1.0;
                if over > 0.0 {
                    let d = 2.0 * k * over * diff.signum() / m;
                    grad[x] -= d;
                    grad[y] += d;
                }
            }
        }
    }

    /// One descent–ascent step: critic (Q_c, g, λ, ν) ascends, the policy descends.
    /// `lr_scale` multiplies every learning rate (the caller's schedule).
    pub fn step(&self, st: &mut State, h: &Hyper, lr_scale: f64, batch: Option<&[Sample]>) -> StepStats {
        let na = self.model.actions;
        let pi = st.policy(na);
        let gr = match batch {
            Some(b) => self.minibatch(st, &pi, b),
            None => self.full_batch(st, &pi),
        };
        st.opt_q.step(&mut st.q, &gr.q, h.lr_tables * lr_scale);
        if self.distance.uses_critic() {
            let mut gg = gr.g.clone();
            self.lipschitz(&st.g, &mut gg);
            st.opt_g.step(&mut st.g, &gg, h.lr_tables * lr_scale);
        }
        let mut s = [st.lambda, st.nu];
        st.opt_s.step(&mut s, &[gr.lambda, gr.nu], h.lr_scalars * lr_scale);
        st.lambda = s[0].max(0.0);
        st.nu = s[1];
        // Policy descends J: through the softmax, ∂J/∂l = π·(∂J/∂π − Σ_b π_b ∂J/∂π_b).
        let mut dl = vec![0.0; pi.len()];
        for s in 0..self.model.states {
            let r = s * na..(s + 1) * na;
            let avg: f64 = r.clone().map(|x| pi[x] * gr.pi[x]).sum();
            for x in r {
                dl[x] = -(pi[x] * (gr.pi[x] - avg));
            }
        }
        st.opt_pi.step(&mut st.logits, &dl, h.lr_policy * lr_scale);
        st.step += 1;
        gr.stats
    }

    /// max |g_x − g_y| / M_xy (WE): ≤ 1 + tolerance when the penalty holds.
    pub fn critic_lipschitz(&self, st: &State) -> f64 {
        lipschitz_ratio(&st.g, &self.metric)
    }
}

/// Cosine decay from 1 to `floor` over `total` steps: descent–ascent oscillates around the
/// saddle at a fixed step size; shrinking it lands on the saddle.
pub fn lr_schedule(step: u64, total: u64, floor: f64) -> f64 {
    let t = step as f64 / total.max(1) as f64;
    floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
}

/// Draws a minibatch with replacement.
pub fn draw(samples: &[Sample], size: usize, g: &mut Rng, out: &mut Vec<Sample>) {
    out.clear();
    for _ in 0..size {
        out.push(samples[g.random_range(0..samples.len())]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::copo::exact::{self, ExactDistance};
    use crate::algo::copo::metric::{GroundMetric, pair_metric};
    use crate::env::gridworld::Gridworld;

    fn problem(beta: f64) -> Problem {
        let model = Gridworld::new(5, 250, 0.5).model();
        let d_ref = exact::cmdp_lp(&model, None, 1.0).unwrap();
        let n = model.pairs();
        Problem {
            model,
            d_ref,
            base: vec![1.0; n],
            metric: pair_metric(GroundMetric::Euclidean, 5, 4),
            budget: beta,
            distance: Distance::WassersteinEntropy,
            alpha_w: 1.0,
            alpha: 0.1,
            lipschitz_penalty: 100.0,
        }
    }

    #[test]
    fn t9_full_batch_matches_the_exact_we_projection() {
        for beta in [0.4, 0.8] {
            let p = problem(beta);
            let ex = exact::projection(
                &p.model,
                &p.d_ref,
                beta,
                ExactDistance::WassersteinEntropy {
                    alpha_w: 1.0,
                    alpha_h: 0.1,
                },
                &p.metric,
                &p.base,
            )
            .unwrap();
            let mut st = State::new(25, 4);
            let h = Hyper {
                lr_tables: 1e-2,
                lr_scalars: 1e-3,
                lr_policy: 1e-2,
            };
            let mut stats = None;
            for i in 0..30_000 {
                stats = Some(p.step(&mut st, &h, lr_schedule(i, 30_000, 0.01), None));
            }
            let occ = p.model.average_occupancy(&st.policy(4));
            let (r, exr) = (p.model.rates(&occ), p.model.rates(&ex.d));
            let l1: f64 = occ.iter().zip(&ex.d).map(|(a, b)| (a - b).abs()).sum();
            assert!(l1 < 0.05, "β={beta}: ‖d − d*‖₁ = {l1}");
            assert!((r.cost - exr.cost).abs() < 1e-2, "β={beta}: {r:?} vs {exr:?}");
            assert!(r.cost <= beta + 1e-2);
            assert!(p.critic_lipschitz(&st) <= 1.0 + 1e-2);
            // Invariants: Σd* = 1 and complementary slackness λ(ρ_C − β) ≈ 0.
            let s = stats.unwrap();
            assert!(s.mass_error.abs() < 1e-2, "{s:?}");
            assert!((st.lambda * (r.cost - beta)).abs() < 1e-2, "λ = {}", st.lambda);
            // Weak duality: the dual never exceeds the primal of the exact optimum.
            assert!(
                s.dual <= ex.objective + 1e-2,
                "dual {} > primal {}",
                s.dual,
                ex.objective
            );
        }
    }

    /// The WE objective as printed (x = e + g with −E_{d^R}[g]) at Q = 0, λ = ν = 0, g ≡ k.
    fn printed_dual(p: &Problem, k: f64) -> f64 {
        let ref_g: f64 = p.d_ref.iter().map(|d| d * k).sum();
        let sum: f64 = (0..p.model.pairs()).map(|_| (0.0 + k - 1.0f64).exp()).sum();
        -sum - ref_g
    }

    #[test]
    fn t4_the_printed_we_sign_is_unbounded_and_the_corrected_one_is_not() {
        let p = problem(0.5);
        let printed: Vec<f64> = [0.0, -5.0, -20.0, -50.0].iter().map(|&k| printed_dual(&p, k)).collect();
        assert!(printed.windows(2).all(|w| w[1] > w[0] + 1.0), "{printed:?}");
        // Corrected (u = e − α_W g): the same direction drives the dual to −∞.
        let corrected = |k: f64| {
            let mut st = State::new(25, 4);
            st.g = vec![k; 100];
            p.full_batch(&st, &st.policy(4)).stats.dual
        };
        // (Steps stay below the exponent's safety clip at 10, where the decrease would stop.)
        let c: Vec<f64> = [0.0, -0.2, -0.5, -1.0].iter().map(|&k| corrected(k)).collect();
        assert!(c.windows(2).all(|w| w[1] < w[0]), "{c:?}");
        assert!(c[3] < -1e4, "{c:?}");
    }
}
