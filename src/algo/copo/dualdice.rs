//! Tabular DualDICE (Nachum et al. 2019; notes §2.2b), the stage-B ratio estimator of
//! Algorithm 1 for discounted settings, in closed form.
//!
//! DualDICE with f(x) = x²/2 minimizes over ν
//!   ½·E_D[(ν(s,a) − γ·E_{a'∼π}ν(s',a'))²] − (1−γ)·E_{s0∼μ, a0∼π}[ν(s0,a0)]
//! and returns ζ = ν − γP^πν. On a tabular dataset E_D uses the empirical pair distribution D
//! and transitions P̂, so the optimum satisfies (I − γP̂^π)ᵀ D ζ = (1−γ)μπ: D·ζ is the
//! discounted occupancy of π under the empirical model, ζ = d̂^π_γ / D. dice_rl's
//! `tabular_dual_dice.py` solves the same normal equations with a 1e-8 ridge; here the
//! occupancy is computed by its convergent power series instead of a dense solve.

use super::data::Empirical;

/// ζ(s,a) ≈ d^π_γ(s,a)/d^D(s,a) on pairs the data contains (0 elsewhere).
#[derive(Debug, Clone)]
pub struct Ratio {
    pub zeta: Vec<f64>,
    /// Discounted occupancy π puts on pairs the data never shows (ζ cannot carry it).
    pub unseen_mass: f64,
}

/// The closed-form tabular DualDICE ratio of policy `pi[s·A + a]` at discount `gamma` < 1.
pub fn tabular_dual_dice(emp: &Empirical, pi: &[f64], gamma: f64) -> Ratio {
    let d_pi = emp.model.discounted_occupancy(pi, gamma);
    let mut unseen_mass = 0.0;
    let zeta = d_pi
        .iter()
        .zip(&emp.d_data)
        .map(|(d, dd)| {
            if *dd > 0.0 {
                d / dd
            } else {
                unseen_mass += d;
                0.0
            }
        })
        .collect();
    Ratio { zeta, unseen_mass }
}

/// The normalized value estimate mean_D[ζ·r] = Σ_x D(x)·ζ(x)·r̂(x).
pub fn value(emp: &Empirical, ratio: &Ratio) -> f64 {
    (0..ratio.zeta.len())
        .map(|x| emp.d_data[x] * ratio.zeta[x] * emp.model.r[x])
        .sum()
}
