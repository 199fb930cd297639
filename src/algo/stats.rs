//! Correlations over paired samples (statrs' moments and ranks).

use statrs::statistics::{Data, OrderStatistics, RankTieBreaker, Statistics};

/// Pearson correlation (None when either side is constant or fewer than two pairs).
pub fn correlation(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len().min(y.len());
    if n < 2 {
        return None;
    }
    let (x, y) = (&x[..n], &y[..n]);
    let (sx, sy) = (x.std_dev(), y.std_dev());
    (sx > 0.0 && sy > 0.0).then(|| x.covariance(y) / (sx * sy))
}

/// Spearman rank correlation (ties share their average rank); pairs with a non-finite side are
/// left out.
pub fn rank_correlation(x: &[f64], y: &[f64]) -> Option<f64> {
    let (fx, fy): (Vec<f64>, Vec<f64>) = x
        .iter()
        .zip(y)
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .map(|(a, b)| (*a, *b))
        .unzip();
    let rx = Data::new(fx).ranks(RankTieBreaker::Average);
    let ry = Data::new(fy).ranks(RankTieBreaker::Average);
    correlation(&rx, &ry)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn correlations_on_known_pairs() {
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let y = [2.0, 4.1, 5.9, 8.2, 9.8];
        assert!((correlation(&x, &y).unwrap_or(0.0) - 0.9989).abs() < 1e-3);
        // Monotone but not linear: Spearman is exactly 1, Pearson is not.
        let cubes: Vec<f64> = x.iter().map(|v: &f64| v.powi(5)).collect();
        let near = |r: Option<f64>, want: f64| r.is_some_and(|r| (r - want).abs() < 1e-12);
        assert!(near(rank_correlation(&x, &cubes), 1.0));
        assert!(correlation(&x, &cubes).unwrap_or(1.0) < 0.99);
        let rev: Vec<f64> = x.iter().rev().copied().collect();
        assert!(near(rank_correlation(&x, &rev), -1.0));
        assert_eq!(correlation(&x, &[3.0; 5]), None, "a constant side");
        // Ties: ranks 1.5, 1.5, 3 against 1, 2, 3 give 0.866.
        let r = rank_correlation(&[0.0, 0.0, 1.0], &[1.0, 2.0, 3.0]).unwrap_or(0.0);
        assert!((r - 0.866_025).abs() < 1e-5, "{r}");
        assert!(near(rank_correlation(&[1.0, f64::NAN, 2.0], &[1.0, 5.0, 2.0]), 1.0));
    }
}
