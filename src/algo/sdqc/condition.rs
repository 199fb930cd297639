//! Standardized conditioning for the phase-3 policies (`phase3.standardize_condition`): each
//! policy trains on its conditioning rows shifted and scaled per dimension to the dataset's
//! mean 0 and spread 1, and the exported network has that affine map folded into its input
//! layer, so serving reads the raw z (or observation) unchanged. Why: z lies on the unit
//! sphere, and across a dataset's states its coordinates vary far less than the noisy action
//! and the time features beside them in the input layer (docs/algorithms/sdqc.md, "Policy
//! inputs").

use serde_json::{Value, json};

use super::config::PolicyCondition;

/// Below this spread a dimension is treated as constant (only shifted).
const MIN_SPREAD: f32 = 1e-3;

/// x ↦ (x − shift) · scale, per dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct Affine {
    pub shift: Vec<f32>,
    pub scale: Vec<f32>,
    /// Each dimension's spread (standard deviation) on the data it was fitted on.
    pub spread: Vec<f32>,
}

impl Affine {
    /// Mean and 1/std of each of the `width` columns of row-major `rows`.
    pub fn fit(rows: &[f32], width: usize) -> Self {
        let n = (rows.len() / width.max(1)).max(1) as f64;
        let mut mean = vec![0.0f64; width];
        let mut sq = vec![0.0f64; width];
        for row in rows.chunks_exact(width.max(1)) {
            for ((m, s), &x) in mean.iter_mut().zip(sq.iter_mut()).zip(row) {
                *m += x as f64;
                *s += (x as f64) * (x as f64);
            }
        }
        let shift: Vec<f32> = mean.iter().map(|m| (m / n) as f32).collect();
        let spread: Vec<f32> = mean
            .iter()
            .zip(&sq)
            .map(|(m, s)| (s / n - (m / n) * (m / n)).max(0.0).sqrt() as f32)
            .collect();
        let scale = spread
            .iter()
            .map(|&sd| if sd < MIN_SPREAD { 1.0 } else { 1.0 / sd })
            .collect();
        Self { shift, scale, spread }
    }

    /// The smallest, median and largest per-dimension spread (for the job result).
    pub fn spread_summary(&self) -> Value {
        let mut s = self.spread.clone();
        s.sort_by(f32::total_cmp);
        match (s.first(), s.get(s.len() / 2), s.last()) {
            (Some(lo), Some(mid), Some(hi)) => json!({"dims": s.len(), "min": lo, "median": mid, "max": hi}),
            _ => json!({"dims": 0}),
        }
    }

    /// This map followed by `other`'s on the next dimensions (for [z_r, z_h]).
    pub fn concat(&self, other: &Affine) -> Self {
        Self {
            shift: [&self.shift[..], &other.shift[..]].concat(),
            scale: [&self.scale[..], &other.scale[..]].concat(),
            spread: [&self.spread[..], &other.spread[..]].concat(),
        }
    }

    /// Applies the map to every row of `rows` in place.
    pub fn apply(&self, rows: &mut [f32]) {
        let w = self.shift.len().max(1);
        for row in rows.chunks_exact_mut(w) {
            for ((x, m), k) in row.iter_mut().zip(&self.shift).zip(&self.scale) {
                *x = (*x - m) * k;
            }
        }
    }
}

/// The maps of π_r, π_h and π_to, fitted on the dataset's conditioning rows: z_r and z_h
/// (`zr`, `zh`, `zd` wide) and the observations (`obs`, `od` wide), as `condition` uses them.
pub fn fit(condition: PolicyCondition, zr: &[f32], zh: &[f32], zd: usize, obs: &[f32], od: usize) -> [Affine; 3] {
    match condition {
        PolicyCondition::Representations => {
            let (r, h) = (Affine::fit(zr, zd), Affine::fit(zh, zd));
            let to = r.concat(&h);
            [r, h, to]
        }
        PolicyCondition::State => {
            let s = Affine::fit(obs, od);
            [s.clone(), s.clone(), s]
        }
        PolicyCondition::StateForReward => {
            let (s, h) = (Affine::fit(obs, od), Affine::fit(zh, zd));
            let to = s.concat(&h);
            [s, h, to]
        }
    }
}

/// The job result's `policy_inputs`: per policy, the spread of its conditioning's dimensions on
/// the dataset (before standardization) and whether it was standardized.
pub fn summary(maps: &[Affine; 3], standardized: bool) -> Value {
    let [r, h, to] = maps;
    json!({
        "standardized": standardized,
        "pi_r": r.spread_summary(),
        "pi_h": h.spread_summary(),
        "pi_to": to.spread_summary(),
    })
}

#[cfg(test)]
mod tests {
    use super::Affine;

    #[test]
    fn standardizes_each_column_and_leaves_constant_ones_unscaled() {
        // Column 0: 1, 3 (mean 2, sd 1); column 1: constant 5.
        let rows = [1.0, 5.0, 3.0, 5.0];
        let a = Affine::fit(&rows, 2);
        assert_eq!(a.shift, vec![2.0, 5.0]);
        assert_eq!(a.scale, vec![1.0, 1.0]);
        assert_eq!(a.spread, vec![1.0, 0.0]);
        let b = Affine::fit(&[0.0, 0.0, 0.5, 0.0], 2);
        assert_eq!(b.scale[0], 4.0);
        let mut x = rows;
        a.apply(&mut x);
        assert_eq!(x, [-1.0, 0.0, 1.0, 0.0]);
        let c = a.concat(&b);
        assert_eq!(c.shift, vec![2.0, 5.0, 0.25, 0.0]);
        assert_eq!(c.scale, vec![1.0, 1.0, 4.0, 1.0]);
        assert_eq!(c.spread_summary()["median"], serde_json::json!(0.25));
    }
}
