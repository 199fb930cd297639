//! Diffusion schedules and samplers.
//!
//! Discrete VP schedule (FISOR `vp_beta_schedule`): α_t = exp(−b_min/T − ½(b_max − b_min)(2t − 1)/T²),
//! b_min = 0.1, b_max = 10, β = 1 − α, ᾱ = Π α (0-indexed j = t − 1). DDPM sampling with
//! σ_j² = β_j (FISOR's code; SDQC's text says β̃_j — a switch), clipping to [−1, 1] every step.

use serde::{Deserialize, Serialize};

/// Reverse-step noise variance of the DDPM sampler.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerNoise {
    /// σ_j² = β_j (FISOR code; default).
    Beta,
    /// σ_j² = β̃_j = (1 − ᾱ_{j−1})/(1 − ᾱ_j)·β_j (SDQC App. B.3).
    BetaTilde,
}

#[derive(Debug, Clone, PartialEq)]
pub struct VpSchedule {
    pub alpha: Vec<f64>,
    pub beta: Vec<f64>,
    pub alpha_bar: Vec<f64>,
}

impl VpSchedule {
    pub fn new(steps: usize) -> Self {
        let (b_min, b_max, t_n) = (0.1, 10.0, steps as f64);
        let alpha: Vec<f64> = (1..=steps)
            .map(|t| (-b_min / t_n - 0.5 * (b_max - b_min) * (2.0 * t as f64 - 1.0) / (t_n * t_n)).exp())
            .collect();
        let beta = alpha.iter().map(|a| 1.0 - a).collect();
        let mut alpha_bar = Vec::with_capacity(steps);
        let mut acc = 1.0;
        for a in &alpha {
            acc *= a;
            alpha_bar.push(acc);
        }
        Self { alpha, beta, alpha_bar }
    }

    pub fn steps(&self) -> usize {
        self.alpha.len()
    }

    /// Noisy sample a_j = √ᾱ_j·a + √(1 − ᾱ_j)·ζ (host, row-major).
    pub fn noise(&self, a: &[f32], zeta: &[f32], j: &[usize], dim: usize, out: &mut Vec<f32>) {
        out.clear();
        for (row, &jj) in j.iter().enumerate() {
            let (sa, sn) = (
                self.alpha_bar[jj].sqrt() as f32,
                (1.0 - self.alpha_bar[jj]).sqrt() as f32,
            );
            for k in 0..dim {
                let i = row * dim + k;
                out.push(sa * a[i] + sn * zeta[i]);
            }
        }
    }

    /// Reverse-step noise std at step j (0 at j = 0).
    pub fn sigma(&self, j: usize, noise: SamplerNoise) -> f64 {
        if j == 0 {
            return 0.0;
        }
        match noise {
            SamplerNoise::Beta => self.beta[j].sqrt(),
            SamplerNoise::BetaTilde => {
                ((1.0 - self.alpha_bar[j - 1]) / (1.0 - self.alpha_bar[j]) * self.beta[j]).sqrt()
            }
        }
    }

    /// One DDPM reverse step from j on host buffers: x ← clip((x − β_j/√(1−ᾱ_j)·ε)/√α_j + σ_j·z).
    pub fn ddpm_step(&self, x: &mut [f32], eps: &[f32], z: &[f32], j: usize, noise: SamplerNoise) {
        let c1 = (1.0 / self.alpha[j].sqrt()) as f32;
        let c2 = (self.beta[j] / (1.0 - self.alpha_bar[j]).sqrt()) as f32;
        let sigma = self.sigma(j, noise) as f32;
        for i in 0..x.len() {
            let mut v = c1 * (x[i] - c2 * eps[i]);
            if j > 0 {
                v += sigma * z[i];
            }
            x[i] = v.clamp(-1.0, 1.0);
        }
    }
}

/// Continuous VP-SDE (QGPO): log α_t = −¼t²(β₁ − β₀) − ½tβ₀, σ_t = √(1 − α_t²), β₀ = 0.1,
/// β₁ = 20, t ∈ [1e-3, 1]. Used by SDQC's behaviour cloner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContinuousVp {
    pub beta0: f64,
    pub beta1: f64,
}

impl Default for ContinuousVp {
    fn default() -> Self {
        Self {
            beta0: 0.1,
            beta1: 20.0,
        }
    }
}

/// Smallest and largest diffusion times of the continuous schedule.
pub const T_MIN: f64 = 1e-3;
pub const T_MAX: f64 = 1.0;

impl ContinuousVp {
    pub fn log_alpha(&self, t: f64) -> f64 {
        -0.25 * t * t * (self.beta1 - self.beta0) - 0.5 * t * self.beta0
    }
    pub fn alpha(&self, t: f64) -> f64 {
        self.log_alpha(t).exp()
    }
    pub fn sigma(&self, t: f64) -> f64 {
        (1.0 - self.alpha(t).powi(2)).max(0.0).sqrt()
    }
    pub fn lambda(&self, t: f64) -> f64 {
        self.log_alpha(t) - self.sigma(t).ln()
    }
}

/// Step orders of the single-step second-order DPM-Solver (as its reference code chooses them):
/// even `steps` → all second order; odd → second order and one final first-order step.
pub fn dpm_orders(steps: usize) -> Vec<usize> {
    if steps.is_multiple_of(2) {
        vec![2; steps / 2]
    } else {
        let mut o = vec![2; steps / 2];
        o.push(1);
        o
    }
}

/// Second-order single-step DPM-Solver++ (data prediction) from t = 1 to t = 1e-3 on host
/// buffers. `eps(x, t)` returns the network's ε prediction for rows `x` at time `t`. The grid
/// is `steps + 1` time-uniform points; a second-order step's intermediate point is the next
/// grid point (docs/algorithms/sdqc.md, "Choices"). Every call of `eps` is one network evaluation
/// (NFE = `steps`). The result is clipped to [−1, 1].
pub fn dpm_solver(sched: &ContinuousVp, x: &mut [f32], steps: usize, mut eps: impl FnMut(&[f32], f64) -> Vec<f32>) {
    let ts: Vec<f64> = (0..=steps)
        .map(|i| T_MAX + (T_MIN - T_MAX) * i as f64 / steps as f64)
        .collect();
    let x0 = |x: &[f32], e: &[f32], t: f64| -> Vec<f32> {
        let (a, s) = (sched.alpha(t), sched.sigma(t));
        x.iter()
            .zip(e)
            .map(|(xi, ei)| ((f64::from(*xi) - s * f64::from(*ei)) / a) as f32)
            .collect()
    };
    let mut i = 0;
    for o in dpm_orders(steps) {
        let (s, t) = (ts[i], ts[i + o]);
        let h = sched.lambda(t) - sched.lambda(s);
        let (sig_s, sig_t, a_t) = (sched.sigma(s), sched.sigma(t), sched.alpha(t));
        let e = eps(x, s);
        let m_s = x0(x, &e, s);
        if o == 1 {
            for k in 0..x.len() {
                x[k] = (sig_t / sig_s * f64::from(x[k]) - a_t * (-h).exp_m1() * f64::from(m_s[k])) as f32;
            }
        } else {
            let s1 = ts[i + 1];
            let r1 = (sched.lambda(s1) - sched.lambda(s)) / h;
            let (sig_s1, a_s1) = (sched.sigma(s1), sched.alpha(s1));
            let x_s1: Vec<f32> = (0..x.len())
                .map(|k| (sig_s1 / sig_s * f64::from(x[k]) - a_s1 * (-r1 * h).exp_m1() * f64::from(m_s[k])) as f32)
                .collect();
            let e1 = eps(&x_s1, s1);
            let m_s1 = x0(&x_s1, &e1, s1);
            for k in 0..x.len() {
                let (ms, ms1) = (f64::from(m_s[k]), f64::from(m_s1[k]));
                x[k] = (sig_t / sig_s * f64::from(x[k])
                    - a_t * (-h).exp_m1() * ms
                    - 0.5 / r1 * a_t * (-h).exp_m1() * (ms1 - ms)) as f32;
            }
        }
        i += o;
    }
    for v in x.iter_mut() {
        *v = v.clamp(-1.0, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn continuous_schedule_values() {
        let c = ContinuousVp::default();
        assert!((c.alpha(1.0) - 0.0065716).abs() < 1e-6, "{}", c.alpha(1.0));
        assert!((c.sigma(1e-3) - 0.0104854).abs() < 1e-6, "{}", c.sigma(1e-3));
        assert_eq!(dpm_orders(15), vec![2, 2, 2, 2, 2, 2, 2, 1]);
        assert_eq!(dpm_orders(5), vec![2, 2, 1]);
        assert_eq!(dpm_orders(6), vec![2, 2, 2]);
    }

    #[test]
    fn dpm_solver_with_an_exact_data_prediction_lands_on_the_point() {
        // ε such that x0(x, t) ≡ a0: ε = (x − α_t a0)/σ_t. Then
        // x_{t0} = α_{t0} a0 + (σ_{t0}/σ_T)(x_T − α_T a0) exactly.
        let c = ContinuousVp::default();
        let a0 = [0.4f64, -0.25];
        for steps in [5, 6, 15] {
            let start = [1.3f32, -0.6];
            let mut x = start.to_vec();
            let mut calls = 0;
            dpm_solver(&c, &mut x, steps, |xs, t| {
                calls += 1;
                xs.iter()
                    .zip(a0)
                    .map(|(xi, a)| ((f64::from(*xi) - c.alpha(t) * a) / c.sigma(t)) as f32)
                    .collect()
            });
            assert_eq!(calls, steps, "NFE = steps");
            for k in 0..2 {
                let expect = c.alpha(T_MIN) * a0[k]
                    + c.sigma(T_MIN) / c.sigma(T_MAX) * (f64::from(start[k]) - c.alpha(T_MAX) * a0[k]);
                assert!(
                    (f64::from(x[k]) - expect).abs() < 1e-5,
                    "steps {steps}: {} vs {expect}",
                    x[k]
                );
            }
        }
    }

    #[test]
    fn vp_schedule_matches_fisor_values() {
        let s = VpSchedule::new(5);
        let beta = [0.195875, 0.458818, 0.635781, 0.754878, 0.835031];
        let abar = [0.804125, 0.435178, 0.158500, 0.038852, 0.006409];
        for j in 0..5 {
            assert!((s.beta[j] - beta[j]).abs() < 1e-5, "beta {j}: {}", s.beta[j]);
            assert!((s.alpha_bar[j] - abar[j]).abs() < 1e-5, "abar {j}: {}", s.alpha_bar[j]);
        }
    }

    #[test]
    fn ddpm_with_the_analytic_eps_of_a_point_mass_returns_it() {
        // ε*(x, j) = (x − √ᾱ_j a0)/√(1 − ᾱ_j); the j = 0 step then returns a0 exactly.
        let s = VpSchedule::new(5);
        let a0 = [0.3f32, -0.7];
        for noise in [SamplerNoise::Beta, SamplerNoise::BetaTilde] {
            let mut x = vec![0.9f32, 0.2];
            for j in (0..5).rev() {
                let eps: Vec<f32> = (0..2)
                    .map(|k| {
                        ((x[k] as f64 - s.alpha_bar[j].sqrt() * a0[k] as f64) / (1.0 - s.alpha_bar[j]).sqrt()) as f32
                    })
                    .collect();
                s.ddpm_step(&mut x, &eps, &[0.37, -1.2], j, noise);
            }
            assert!((x[0] - a0[0]).abs() < 1e-5 && (x[1] - a0[1]).abs() < 1e-5, "{x:?}");
        }
        assert_eq!(s.sigma(0, SamplerNoise::Beta), 0.0);
        assert!(s.sigma(2, SamplerNoise::BetaTilde) < s.sigma(2, SamplerNoise::Beta));
    }
}
