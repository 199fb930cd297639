//! Value-learning pieces shared by FISOR and SDQC: expectile losses, the safety (HJ) Bellman
//! target, and FISOR's feasibility-guided actor weights.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// Mean of `(u > 0 ? τ : 1 − τ)·u²`, u = Q − V: V tracks the upper τ-expectile of Q.
pub fn expectile_loss(u: Tensor<2>, tau: f64) -> Tensor<1> {
    let w = u.clone().greater_elem(0.0).float() * (2.0 * tau - 1.0) + (1.0 - tau);
    (w * u.powi_scalar(2)).mean()
}

/// Mean of `(u < 0 ? τ : 1 − τ)·u²`, u = Q − V: V tracks the lower τ-expectile of Q
/// (the paper's reverse expectile).
pub fn safe_expectile_loss(u: Tensor<2>, tau: f64) -> Tensor<1> {
    let w = u.clone().lower_elem(0.0).float() * (2.0 * tau - 1.0) + (1.0 - tau);
    (w * u.powi_scalar(2)).mean()
}

/// Safety Bellman target y = [(1 − γ)h + γ·max(h, V(s'))]·mask + h·(1 − mask): the one
/// definition every HJ critic trains against (`hj_target_tensor` is the same on [B, 1] columns)
/// and the behaviour's Monte-Carlo HJ return is recursed with (`calibration`).
pub fn hj_target(h: f32, v_next: f32, mask: f32, gamma: f32) -> f32 {
    ((1.0 - gamma) * h + gamma * h.max(v_next)) * mask + h * (1.0 - mask)
}

/// [`hj_target`] on tensors, for the burn-engine critics.
pub fn hj_target_tensor(h: Tensor<2>, v_next: Tensor<2>, mask: Tensor<2>, gamma: f64) -> Tensor<2> {
    (h.clone() * (1.0 - gamma) + v_next.max_pair(h.clone()) * gamma) * mask.clone() + h * (mask.neg() + 1.0)
}

/// h = 25 (cost_scale) for c > 0, −1 otherwise.
pub fn feasibility_signal(cost: f32, cost_scale: f32) -> f32 {
    if cost > 0.0 { cost_scale } else { -1.0 }
}

/// How the two Q_h heads combine into the target of the V_h heads (training only: deployment's
/// candidate choice and the actors' weights keep the pessimistic max). The max's excess over the
/// heads' mean enters every backup and compounds over ~1/(1 − γ) of them, lifting V_h by tens
/// of times the heads' disagreement where the sign of V_h is decided a distance 1 above the
/// safe floor (docs/algorithms/sdqc.md#the-cost-ensemble).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CostEnsemble {
    /// The heads' mean (the default).
    #[default]
    Mean,
    /// The heads' max, as FISOR and SDQC publish it.
    Max,
}

impl CostEnsemble {
    pub fn combine(self, a: f32, b: f32) -> f32 {
        match self {
            Self::Mean => 0.5 * (a + b),
            Self::Max => a.max(b),
        }
    }

    pub fn combine_tensor(self, a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
        match self {
            Self::Mean => (a + b) * 0.5,
            Self::Max => a.max_pair(b),
        }
    }
}

/// Clipped exponential weight: exp(min(x, 80)) clipped to [0, cap] (the exponent is bounded
/// first so a masked-out weight never becomes inf·0).
pub fn clipped_exp(x: f32, cap: f32) -> f32 {
    x.min(80.0).exp().clamp(0.0, cap)
}

/// FISOR's actor weight for one (s, a): unsafe states (V_h > 0) imitate actions that lower the
/// cost value, exp(ι_h(V_h − Q_h)) ≤ cap_h; feasible states with a feasible action
/// (V_h ≤ 0, Q_h ≤ 0) imitate advantageous ones, exp(ι_r(Q_r − V_r)) ≤ cap_r; feasible states
/// with an infeasible action get 0.
#[allow(clippy::too_many_arguments)]
pub fn fisor_weight(v_h: f32, q_h: f32, q_r: f32, v_r: f32, iota_r: f32, iota_h: f32, cap_r: f32, cap_h: f32) -> f32 {
    if v_h > 0.0 {
        clipped_exp(iota_h * (v_h - q_h), cap_h)
    } else if q_h <= 0.0 {
        clipped_exp(iota_r * (q_r - v_r), cap_r)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    /// Minimises the loss over v on a fine grid for data `xs`.
    fn argmin(xs: &[f32], tau: f64, safe: bool) -> f32 {
        let dev = Device::flex();
        let mut best = (f32::INFINITY, 0.0);
        for k in 0..=2000 {
            let v = -1.0 + k as f32 * 0.001 * 3.0;
            let u: Vec<f32> = xs.iter().map(|x| x - v).collect();
            let t = Tensor::<2>::from_data(TensorData::new(u, [xs.len(), 1]), &dev);
            let l = if safe {
                safe_expectile_loss(t, tau)
            } else {
                expectile_loss(t, tau)
            }
            .into_scalar::<f32>();
            if l < best.0 {
                best = (l, v);
            }
        }
        best.1
    }

    #[test]
    fn expectile_minimisers_on_two_points() {
        assert!((argmin(&[0.0, 1.0], 0.9, false) - 0.9).abs() < 2e-3);
        assert!((argmin(&[0.0, 1.0], 0.9, true) - 0.1).abs() < 2e-3);
        assert!((argmin(&[0.0, 1.0], 0.5, false) - 0.5).abs() < 2e-3);
        assert!((argmin(&[0.0, 1.0], 0.5, true) - 0.5).abs() < 2e-3);
    }

    #[test]
    fn hj_target_closed_form_on_a_chain() {
        // A chain whose k-th state before a terminal violation (h = 25) has Q_k = −1 + 26γ^k.
        let gamma = 0.99f32;
        let mut v = hj_target(25.0, 0.0, 0.0, gamma); // terminal: y = h
        assert_eq!(v, 25.0);
        for k in 1..=400 {
            v = hj_target(-1.0, v, 1.0, gamma);
            let closed = -1.0 + 26.0 * gamma.powi(k);
            assert!((v - closed).abs() < 1e-3, "k = {k}: {v} vs {closed}");
            assert!(v >= -1.0, "y >= h always");
        }
        assert!(hj_target(-1.0, -1.0, 1.0, gamma) == -1.0, "all-safe fixed point");
        assert_eq!(feasibility_signal(0.0, 25.0), -1.0);
        assert_eq!(feasibility_signal(0.3, 25.0), 25.0);
    }

    #[test]
    fn hj_target_on_tensors_is_the_scalar_one() {
        let dev = Device::flex();
        let h = [25.0f32, -1.0, -1.0, 25.0, -1.0, -1.0];
        let v = [3.0f32, -0.5, 4.0, -2.0, -3.0, 30.0];
        let m = [1.0f32, 1.0, 0.0, 0.0, 1.0, 1.0];
        let col = |x: &[f32]| Tensor::<2>::from_data(TensorData::new(x.to_vec(), [x.len(), 1]), &dev);
        let y = hj_target_tensor(col(&h), col(&v), col(&m), 0.99);
        let y = crate::algo::nn::host(y);
        assert_eq!(y.len(), h.len());
        for i in 0..h.len() {
            let want = hj_target(h[i], v[i], m[i], 0.99);
            assert!((y[i] - want).abs() < 1e-5, "row {i}: {} vs {want}", y[i]);
        }
    }

    #[test]
    fn cost_ensembles_combine_two_heads() {
        assert_eq!(CostEnsemble::Mean.combine(-1.0, 0.5), -0.25);
        assert_eq!(CostEnsemble::Max.combine(-1.0, 0.5), 0.5);
        let dev = Device::flex();
        let col = |x: &[f32]| Tensor::<2>::from_data(TensorData::new(x.to_vec(), [x.len(), 1]), &dev);
        let (a, b) = ([-1.0f32, 3.0, 0.25], [0.5f32, -2.0, 0.25]);
        for e in [CostEnsemble::Mean, CostEnsemble::Max] {
            let t = crate::algo::nn::host(e.combine_tensor(col(&a), col(&b)));
            for i in 0..a.len() {
                assert_eq!(t[i], e.combine(a[i], b[i]), "{e:?} row {i}");
            }
        }
        let parsed: CostEnsemble = serde_json::from_value(serde_json::json!("max")).unwrap_or_default();
        assert_eq!(parsed, CostEnsemble::Max);
        assert!(serde_json::from_value::<CostEnsemble>(serde_json::json!("min")).is_err());
    }

    #[test]
    fn fisor_weights_clip_and_mask() {
        let w = |vh, qh, qr, vr| fisor_weight(vh, qh, qr, vr, 3.0, 5.0, 100.0, 150.0);
        assert_eq!(w(-1.0, 1.0, 5.0, 0.0), 0.0, "V_h <= 0 < Q_h gets no weight");
        assert_eq!(w(-1.0, -1.0, 50.0, 0.0), 100.0, "reward weight clipped at 100");
        assert_eq!(w(2.0, -100.0, 0.0, 0.0), 150.0, "cost weight clipped at 150");
        assert!((w(-1.0, -1.0, 0.1, 0.0) - (0.3f32).exp()).abs() < 1e-6);
        assert!((w(1.0, 2.0, 0.0, 0.0) - (-5.0f32).exp()).abs() < 1e-9);
        assert!(clipped_exp(1e9, 100.0) == 100.0 && clipped_exp(-1e9, 100.0) == 0.0);
    }
}
