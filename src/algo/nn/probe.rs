//! Linear probes: how much of a target (the observation) a representation keeps, as the
//! held-out R² of a ridge regression from the representation to each target dimension. A
//! diagnostic for learned encoders (SDQC's z_r, z_h): a low R² on the dimensions a policy needs
//! says the encoder dropped them — linearly, at least; a nonlinear readout may recover more.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// Ridge strength relative to the mean diagonal of XᵀX (scale-free; only guards against a
/// singular system when some z dimensions are collinear).
const RIDGE: f64 = 1e-6;

/// Variance below this (per row) marks a target dimension as constant: no R² for it.
const CONSTANT: f64 = 1e-12;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Probe {
    /// Held-out R² per target dimension (`None` where the target is constant on the held-out rows).
    pub r2: Vec<Option<f64>>,
    /// Mean over the non-constant dimensions (`None` if all are constant).
    pub r2_mean: Option<f64>,
    pub fit_rows: usize,
    pub scored_rows: usize,
}

impl Probe {
    /// Mean R² over `dims` (those with a value; clamped to the target's width), e.g. one
    /// sensor group of the observation.
    pub fn mean_over(&self, dims: std::ops::Range<usize>) -> Option<f64> {
        let n = self.r2.len();
        mean(&self.r2[dims.start.min(n)..dims.end.clamp(dims.start.min(n), n)])
    }
}

fn mean(v: &[Option<f64>]) -> Option<f64> {
    let known: Vec<f64> = v.iter().flatten().copied().collect();
    (!known.is_empty()).then(|| known.iter().sum::<f64>() / known.len() as f64)
}

/// Fits y ≈ W·(x − x̄) + ȳ on the even rows, scores it on the odd rows (so a representation
/// wider than the data cannot score by memorising). `x`: rows × `xd`, `y`: rows × `yd`,
/// row-major. Returns `None` with fewer than 4 rows or mismatched lengths.
pub fn linear_probe(x: &[f32], xd: usize, y: &[f32], yd: usize) -> Option<Probe> {
    if xd == 0 || yd == 0 || !x.len().is_multiple_of(xd) || !y.len().is_multiple_of(yd) || x.len() / xd != y.len() / yd
    {
        return None;
    }
    let rows = x.len() / xd;
    if rows < 4 {
        return None;
    }
    let split = |m: &[f32], d: usize, parity: usize| {
        let sel: Vec<usize> = (parity..rows).step_by(2).collect();
        DMatrix::from_fn(sel.len(), d, |r, c| m[sel[r] * d + c] as f64)
    };
    let (xf, yf) = (split(x, xd, 0), split(y, yd, 0));
    let (xs, ys) = (split(x, xd, 1), split(y, yd, 1));
    let col_means = |m: &DMatrix<f64>| DVector::from_iterator(m.ncols(), m.column_iter().map(|c| c.mean()));
    let (xm, ym) = (col_means(&xf), col_means(&yf));
    let center = |m: &DMatrix<f64>, mu: &DVector<f64>| {
        let mut m = m.clone();
        for (mut c, mu) in m.column_iter_mut().zip(mu.iter()) {
            c.add_scalar_mut(-mu);
        }
        m
    };
    let (xc, yc) = (center(&xf, &xm), center(&yf, &ym));
    let mut gram = xc.transpose() * &xc;
    let ridge = RIDGE * (gram.trace() / xd as f64).max(f64::MIN_POSITIVE);
    for i in 0..xd {
        gram[(i, i)] += ridge;
    }
    let w = gram.cholesky()?.solve(&(xc.transpose() * &yc));
    let pred = center(&xs, &xm) * w;
    let scored = ys.nrows();
    let r2: Vec<Option<f64>> = (0..yd)
        .map(|j| {
            let col = ys.column(j);
            let mu = col.mean();
            let sst: f64 = col.iter().map(|v| (v - mu).powi(2)).sum();
            let sse: f64 = col
                .iter()
                .zip(pred.column(j).iter())
                .map(|(v, p)| (v - (p + ym[j])).powi(2))
                .sum();
            (sst > CONSTANT * scored as f64).then(|| 1.0 - sse / sst)
        })
        .collect();
    Some(Probe {
        r2_mean: mean(&r2),
        r2,
        fit_rows: xf.nrows(),
        scored_rows: scored,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    fn data(rows: usize, seed: u64) -> Vec<f32> {
        let mut g = crate::rng::rng(seed);
        (0..rows * 3).map(|_| g.random_range(-1.0f32..1.0)).collect()
    }

    #[test]
    fn a_linear_map_of_the_target_scores_one_and_noise_scores_about_zero() {
        let rows = 2_000;
        let s = data(rows, 1);
        // y = [s0 + 2 s1, 0.5 (constant), a column independent of s].
        let noise = data(rows, 2);
        let y: Vec<f32> = (0..rows)
            .flat_map(|r| [s[3 * r] + 2.0 * s[3 * r + 1], 0.5, noise[3 * r]])
            .collect();
        let p = linear_probe(&s, 3, &y, 3).unwrap();
        assert_eq!((p.fit_rows, p.scored_rows), (1_000, 1_000));
        assert!(p.r2[0].unwrap() > 0.999_999, "{:?}", p.r2);
        assert_eq!(p.r2[1], None);
        let r_noise = p.r2[2].unwrap();
        assert!(r_noise.abs() < 0.02, "{r_noise}");
        let m = p.r2_mean.unwrap();
        assert!((m - (p.r2[0].unwrap() + r_noise) / 2.0).abs() < 1e-12);
        assert_eq!(p.mean_over(0..1), p.r2[0]);
        assert_eq!(p.mean_over(0..usize::MAX), p.r2_mean);
        assert_eq!(p.mean_over(5..9), None);
    }

    #[test]
    fn a_representation_that_drops_a_dimension_cannot_recover_it() {
        let rows = 1_000;
        let s = data(rows, 3);
        // z keeps s0 and s1 (mixed), drops s2.
        let z: Vec<f32> = (0..rows)
            .flat_map(|r| [s[3 * r] - s[3 * r + 1], s[3 * r] + s[3 * r + 1]])
            .collect();
        let p = linear_probe(&z, 2, &s, 3).unwrap();
        assert!(p.r2[0].unwrap() > 0.999 && p.r2[1].unwrap() > 0.999, "{:?}", p.r2);
        assert!(p.r2[2].unwrap() < 0.02, "{:?}", p.r2);
    }

    #[test]
    fn mismatched_or_tiny_inputs_give_none() {
        assert_eq!(linear_probe(&[0.0; 6], 2, &[0.0; 4], 1), None);
        assert_eq!(linear_probe(&[0.0; 3], 1, &[0.0; 3], 1), None);
        assert_eq!(linear_probe(&[0.0; 6], 0, &[0.0; 6], 1), None);
    }
}
