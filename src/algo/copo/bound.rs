//! Post-hoc upper confidence bound on the returned policy's average cost, CoinDICE /
//! COptiDICE style: with τ = d^π/d^D at each sample and any state function χ,
//! ℓ = τ·(c + χ(s') − χ(s)) has mean ρ_C(π) (stationarity), so
//!   UB = min_χ max_{q : KL(q ‖ p̂) ≤ ξ/(2n)} E_q[ℓ],   ξ = χ²₁ quantile at the confidence level,
//! is an asymptotic upper bound (generalized empirical likelihood). The inner max is
//! exponential tilting q ∝ p̂·exp(ℓ/T) with T found by bisection; the outer min is convex in χ
//! and solved by Adam (Danskin gradients). Identical (pair, next state, cost) samples are
//! grouped, so the cost is independent of the dataset's length.

use std::collections::BTreeMap;

use statrs::distribution::{ChiSquared, ContinuousCDF};

use super::tabular::Sample;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CostBound {
    /// E_{d^D}[τ·c]: the point estimate.
    pub point: f64,
    pub upper: f64,
    pub confidence: f64,
    /// The divergence radius ξ/(2n).
    pub radius: f64,
}

struct Group {
    p: f64,
    x: usize,
    s: usize,
    next: usize,
    cost: f64,
}

/// Tilts `p` by exp(ℓ/T) to the KL radius; returns q.
fn tilt(p: &[f64], l: &[f64], radius: f64) -> Vec<f64> {
    let q_of = |log_t: f64| -> Vec<f64> {
        let t = log_t.exp();
        let mx = l.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = p.iter().zip(l).map(|(p, l)| p * ((l - mx) / t).exp()).collect();
        let z: f64 = w.iter().sum();
        w.iter().map(|w| w / z).collect()
    };
    let kl = |q: &[f64]| -> f64 {
        q.iter()
            .zip(p)
            .filter(|(q, _)| **q > 0.0)
            .map(|(q, p)| q * (q / p).ln())
            .sum()
    };
    // KL falls as T grows; find the T where it meets the radius.
    let (mut lo, mut hi) = (-30.0f64, 30.0f64);
    if kl(&q_of(lo)) <= radius {
        return q_of(lo);
    }
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if kl(&q_of(mid)) > radius {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    q_of(hi)
}

/// The same kind of bound for continuous data, where the ratio comes as one weight per sample
/// (neural COPO's w = d*/d^D, self-normalized): UB = max_{q : KL(q ‖ p̂) ≤ ξ/(2n)}
/// E_q[w·c] / E_q[w], found as the root of θ ↦ max_q E_q[w·(c − θ)] (decreasing in θ) by
/// bisection. No control variate χ here (the state function of the tabular bound would need a
/// learned network), so it is looser than the tabular one; still an asymptotic upper bound.
pub fn weighted_cost_upper_bound(w: &[f64], c: &[f64], confidence: f64) -> CostBound {
    let n = w.len().max(1) as f64;
    let xi = ChiSquared::new(1.0).map(|d| d.inverse_cdf(confidence)).unwrap_or(3.841);
    let radius = xi / (2.0 * n);
    let wsum: f64 = w.iter().sum();
    let point = w.iter().zip(c).map(|(w, c)| w * c).sum::<f64>() / wsum.max(1e-12);
    let p = vec![1.0 / n; w.len()];
    let g = |theta: f64| -> f64 {
        let l: Vec<f64> = w.iter().zip(c).map(|(w, c)| w * (c - theta)).collect();
        let q = tilt(&p, &l, radius);
        q.iter().zip(&l).map(|(q, l)| q * l).sum()
    };
    let (mut lo, mut hi) = (point, c.iter().copied().fold(point, f64::max));
    if g(hi) >= 0.0 {
        lo = hi;
    }
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if g(mid) >= 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    CostBound {
        point,
        upper: lo.max(point),
        confidence,
        radius,
    }
}

/// `tau[x]` = d^π(x)/d^D(x) per pair; `samples` the dataset's transitions.
pub fn cost_upper_bound(samples: &[Sample], tau: &[f64], states: usize, actions: usize, confidence: f64) -> CostBound {
    let n = samples.len().max(1) as f64;
    let mut groups: BTreeMap<(usize, usize, u64), f64> = BTreeMap::new();
    for s in samples {
        *groups.entry((s.x, s.next, s.cost.to_bits())).or_insert(0.0) += 1.0;
    }
    let groups: Vec<Group> = groups
        .into_iter()
        .map(|((x, next, c), k)| Group {
            p: k / n,
            x,
            s: x / actions,
            next,
            cost: f64::from_bits(c),
        })
        .collect();
    let xi = ChiSquared::new(1.0).map(|d| d.inverse_cdf(confidence)).unwrap_or(3.841);
    let radius = xi / (2.0 * n);
    let p: Vec<f64> = groups.iter().map(|g| g.p).collect();
    let point: f64 = groups.iter().map(|g| g.p * tau[g.x] * g.cost).sum();
    let mut chi = vec![0.0; states];
    let (mut m, mut v) = (vec![0.0; states], vec![0.0; states]);
    let mut best = f64::INFINITY;
    let steps = 400;
    for t in 1..=steps {
        let l: Vec<f64> = groups
            .iter()
            .map(|g| tau[g.x] * (g.cost + chi[g.next] - chi[g.s]))
            .collect();
        let q = tilt(&p, &l, radius);
        let ub: f64 = q.iter().zip(&l).map(|(q, l)| q * l).sum();
        best = best.min(ub);
        let mut grad = vec![0.0; states];
        for (g, q) in groups.iter().zip(&q) {
            grad[g.next] += q * tau[g.x];
            grad[g.s] -= q * tau[g.x];
        }
        let lr = 0.05 * (1.0 - f64::from(t) / f64::from(steps + 1));
        for k in 0..states {
            m[k] = 0.9 * m[k] + 0.1 * grad[k];
            v[k] = 0.999 * v[k] + 0.001 * grad[k] * grad[k];
            let mh = m[k] / (1.0 - 0.9f64.powi(t));
            let vh = v[k] / (1.0 - 0.999f64.powi(t));
            chi[k] -= lr * mh / (vh.sqrt() + 1e-8);
        }
    }
    CostBound {
        point,
        upper: best.max(point),
        confidence,
        radius,
    }
}

#[cfg(test)]
mod weighted_tests {
    use super::*;

    #[test]
    fn weighted_bound_dominates_the_estimate_and_shrinks_with_more_data() {
        // w·c samples from a fixed pattern: the estimate stays, the bound tightens with n.
        let make = |reps: usize| -> (Vec<f64>, Vec<f64>) {
            let base_w = [0.5, 1.0, 1.5, 2.0, 0.2];
            let base_c = [0.0, 1.0, 0.0, 1.0, 1.0];
            let w = (0..reps).flat_map(|_| base_w).collect();
            let c = (0..reps).flat_map(|_| base_c).collect();
            (w, c)
        };
        let (w, c) = make(40);
        let small = weighted_cost_upper_bound(&w, &c, 0.95);
        let want = (1.0 + 2.0 + 0.2) / (0.5 + 1.0 + 1.5 + 2.0 + 0.2);
        assert!((small.point - want).abs() < 1e-12);
        assert!(small.upper > small.point && small.upper <= 1.0, "{small:?}");
        let (w, c) = make(160);
        let big = weighted_cost_upper_bound(&w, &c, 0.95);
        assert!((big.point - want).abs() < 1e-12);
        assert!(big.upper > big.point && big.upper < small.upper, "{big:?} vs {small:?}");
        // Roughly 1/√n: four times the data, about half the width.
        let ratio = (big.upper - big.point) / (small.upper - small.point);
        assert!((0.35..0.7).contains(&ratio), "width ratio {ratio}");
        // A higher confidence level gives a wider bound.
        let (w, c) = make(40);
        assert!(weighted_cost_upper_bound(&w, &c, 0.99).upper > small.upper);
    }
}
