//! Phase 3's per-sample weights for the three diffusion policies, from the frozen phase-2 values
//! of one (s, a): π_r imitates reward-advantageous actions everywhere, π_h actions that lower
//! the cost value, and π_to reward-advantageous actions among the feasible ones only.

use super::config::Phase3;
use crate::algo::iql::clipped_exp;

/// The frozen values one weight needs.
#[derive(Debug, Clone, Copy)]
pub struct SampleValues {
    pub q_r: f32,
    pub v_r: f32,
    pub q_h: f32,
    pub v_low: f32,
}

/// [w_r, w_h, w_to] for one sample.
/// - w_r = exp(ι_r (Q_r − V_r)) ≤ reward clip;
/// - w_h = exp(−ι_h (Q_h − V_h^low)) ≤ cost clip (an action below the state's low cost value
///   weighs more);
/// - w_to = exp(ι_to (Q_r − V_r)) ≤ reward clip where Q_h ≤ 0, else 0.
///
/// With `state_masks`, π_h trains only on infeasible states (V_h^low > 0) and π_to only on
/// feasible ones.
pub fn policy_weights(v: SampleValues, p3: &Phase3) -> [f32; 3] {
    let (cr, ch) = (p3.reward_weight_clip as f32, p3.cost_weight_clip as f32);
    let (a_r, a_h) = (v.q_r - v.v_r, v.q_h - v.v_low);
    let wr = clipped_exp(p3.iota_r as f32 * a_r, cr);
    let mut wh = clipped_exp(-(p3.iota_h as f32) * a_h, ch);
    let mut wto = if v.q_h <= 0.0 {
        clipped_exp(p3.iota_to as f32 * a_r, cr)
    } else {
        0.0
    };
    if p3.state_masks {
        if v.v_low > 0.0 {
            wto = 0.0;
        } else {
            wh = 0.0;
        }
    }
    [wr, wh, wto]
}

/// How one policy's weights spread over the dataset (the job result's `policy_weights`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct WeightSpread {
    /// Kish's effective sample size over the dataset's size, (Σw)² / (n·Σw²): 1 when every
    /// sample weighs the same, 1/n when one sample carries all the weight.
    pub effective_fraction: f64,
    /// Share of samples with weight 0 (π_to's infeasible actions, the state masks).
    pub zero: f64,
    /// Share of samples at the clip.
    pub clipped: f64,
}

/// [`WeightSpread`] of π_r, π_h, π_to over all samples.
pub fn spread(samples: impl Iterator<Item = SampleValues>, p3: &Phase3) -> [WeightSpread; 3] {
    let clips = [p3.reward_weight_clip, p3.cost_weight_clip, p3.reward_weight_clip];
    let (mut sum, mut sq, mut zero, mut clipped, mut n) = ([0f64; 3], [0f64; 3], [0usize; 3], [0usize; 3], 0usize);
    for v in samples {
        n += 1;
        for (k, w) in policy_weights(v, p3).into_iter().enumerate() {
            let w = w as f64;
            sum[k] += w;
            sq[k] += w * w;
            zero[k] += usize::from(w == 0.0);
            clipped[k] += usize::from(w >= clips[k] as f32 as f64);
        }
    }
    let nf = n.max(1) as f64;
    std::array::from_fn(|k| WeightSpread {
        effective_fraction: if sq[k] > 0.0 {
            sum[k] * sum[k] / (nf * sq[k])
        } else {
            0.0
        },
        zero: zero[k] as f64 / nf,
        clipped: clipped[k] as f64 / nf,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::sdqc::SdqcConfig;
    use serde_json::json;

    fn p3(extra: serde_json::Value) -> Phase3 {
        let mut cfg = json!({"preset": "cpu-small", "phase3": {"iota_r": 3.0, "iota_to": 2.0, "iota_h": 5.0,
            "reward_weight_clip": 100.0, "cost_weight_clip": 150.0}});
        if let (Some(p), Some(e)) = (cfg["phase3"].as_object_mut(), extra.as_object()) {
            p.extend(e.clone());
        }
        match SdqcConfig::parse(&cfg) {
            Ok((c, _)) => c.phase3,
            Err(e) => panic!("config: {e}"),
        }
    }

    fn sv(q_r: f32, v_r: f32, q_h: f32, v_low: f32) -> SampleValues {
        SampleValues { q_r, v_r, q_h, v_low }
    }

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() <= 1e-6 * b.abs().max(1.0)
    }

    #[test]
    fn advantages_set_the_exponents() {
        let p = p3(json!({}));
        let [wr, wh, wto] = policy_weights(sv(1.2, 1.0, -0.5, -0.3), &p);
        assert!(close(wr, (3.0f32 * 0.2).exp()), "w_r {wr}");
        // Q_h below V_h^low: the action is safer than the state's low value, weight > 1.
        assert!(close(wh, (5.0f32 * 0.2).exp()), "w_h {wh}");
        assert!(close(wto, (2.0f32 * 0.2).exp()), "w_to {wto}");
        // A worse action weighs less than 1 on both sides.
        let [wr, wh, _] = policy_weights(sv(0.5, 1.0, 0.1, -0.3), &p);
        assert!(wr < 1.0 && close(wr, (-1.5f32).exp()));
        assert!(wh < 1.0 && close(wh, (-2.0f32).exp()));
    }

    #[test]
    fn the_spread_counts_how_many_samples_carry_the_weight() {
        let p = p3(json!({}));
        // Equal weights: every sample counts.
        let same = spread(std::iter::repeat_n(sv(1.0, 1.0, 0.0, 0.0), 10), &p);
        assert!(close(same[0].effective_fraction as f32, 1.0) && same[0].zero == 0.0);
        // One sample at the clip (100), nine at exp(3·(−2)): about one sample's worth.
        let mut v = vec![sv(1e3, 0.0, 0.0, 0.0)];
        v.extend(std::iter::repeat_n(sv(-2.0, 0.0, 0.0, 0.0), 9));
        let [r, _, to] = spread(v.into_iter(), &p);
        let (big, small) = (100.0f64, (-6.0f64).exp());
        let want = (big + 9.0 * small).powi(2) / (10.0 * (big * big + 9.0 * small * small));
        assert!((r.effective_fraction - want).abs() < 1e-6, "{r:?} vs {want}");
        assert!(close(r.clipped as f32, 0.1) && close(to.clipped as f32, 0.1));
        // π_to: an infeasible action weighs 0.
        let [.., to] = spread(std::iter::once(sv(1.0, 1.0, 0.5, 0.0)), &p);
        assert_eq!((to.zero, to.effective_fraction), (1.0, 0.0));
    }

    #[test]
    fn infeasible_actions_never_train_the_tradeoff_policy() {
        let p = p3(json!({}));
        let [wr, wh, wto] = policy_weights(sv(9.0, 0.0, 0.01, -1.0), &p);
        assert_eq!(wto, 0.0, "Q_h > 0: π_to ignores the action however rewarding");
        assert_eq!(wr, 100.0, "π_r still sees it, clipped");
        assert!(wh > 0.0);
        let [.., wto] = policy_weights(sv(9.0, 0.0, 0.0, -1.0), &p);
        assert_eq!(wto, 100.0, "Q_h = 0 is feasible");
    }

    #[test]
    fn clips_bound_every_weight() {
        let p = p3(json!({}));
        let [wr, wh, wto] = policy_weights(sv(1e6, -1e6, -1e6, 1e6), &p);
        assert_eq!((wr, wh, wto), (100.0, 150.0, 100.0));
        let [wr, wh, wto] = policy_weights(sv(-1e6, 1e6, -1e6, -1e7), &p);
        assert_eq!((wr, wh, wto), (0.0, 0.0, 0.0));
        for w in policy_weights(sv(f32::MAX, f32::MIN, f32::MIN, f32::MAX), &p) {
            assert!(w.is_finite());
        }
    }

    #[test]
    fn state_masks_split_the_states() {
        let p = p3(json!({"state_masks": true}));
        let [_, wh, wto] = policy_weights(sv(1.0, 0.0, -0.5, 0.4), &p);
        assert_eq!(wto, 0.0, "infeasible state: only π_h");
        assert!(wh > 0.0);
        let [_, wh, wto] = policy_weights(sv(1.0, 0.0, -0.5, -0.4), &p);
        assert_eq!(wh, 0.0, "feasible state: no π_h");
        assert!(wto > 0.0);
        // Without masks π_h trains on the feasible state too.
        let [_, wh, _] = policy_weights(sv(1.0, 0.0, -0.5, -0.4), &p3(json!({})));
        assert!(wh > 0.0);
    }
}
