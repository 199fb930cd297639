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

#[cfg(test)]
mod tests {
    use super::*;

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
