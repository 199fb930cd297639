//! Ground metrics over state-action pairs for the Wasserstein distances (the COPO paper does
//! not fix one). Pairs are indexed x = s·A + a, grid states s = row·width + col.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GroundMetric {
    /// Euclidean on φ(s,a) = [row, col, onehot(a)]: one cell costs 1, another action √2.
    Euclidean,
    /// |Δrow| + |Δcol| + 1[a ≠ a'].
    L1Cell,
    /// 1[(s,a) ≠ (s',a')]: W1 becomes total variation (no grid geometry needed).
    Discrete,
}

/// The n×n matrix of distances, row-major, n = width² · actions... or states · actions for
/// `Discrete` (then `width` is the number of states).
pub fn pair_metric(metric: GroundMetric, width: usize, actions: usize) -> Vec<f64> {
    let states = match metric {
        GroundMetric::Discrete => width,
        _ => width * width,
    };
    let n = states * actions;
    let mut m = vec![0.0; n * n];
    for x in 0..n {
        for y in 0..n {
            let (sx, ax, sy, ay) = (x / actions, x % actions, y / actions, y % actions);
            let (dr, dc) = (
                (sx / width.max(1)) as f64 - (sy / width.max(1)) as f64,
                (sx % width.max(1)) as f64 - (sy % width.max(1)) as f64,
            );
            let da = if ax == ay { 0.0 } else { 1.0 };
            m[x * n + y] = match metric {
                GroundMetric::Euclidean => (dr * dr + dc * dc + 2.0 * da).sqrt(),
                GroundMetric::L1Cell => dr.abs() + dc.abs() + da,
                GroundMetric::Discrete => {
                    if x == y {
                        0.0
                    } else {
                        1.0
                    }
                }
            };
        }
    }
    m
}

/// Largest |g(x) − g(y)| / M(x, y) over all pairs (1 means exactly 1-Lipschitz).
pub fn lipschitz_ratio(g: &[f64], metric: &[f64]) -> f64 {
    let n = g.len();
    let mut worst: f64 = 0.0;
    for x in 0..n {
        for y in (x + 1)..n {
            let m = metric[x * n + y];
            if m > 0.0 {
                worst = worst.max((g[x] - g[y]).abs() / m);
            }
        }
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_are_metrics() {
        for kind in [GroundMetric::Euclidean, GroundMetric::L1Cell] {
            let m = pair_metric(kind, 3, 4);
            let n = 36;
            for x in 0..n {
                assert_eq!(m[x * n + x], 0.0);
                for y in 0..n {
                    assert_eq!(m[x * n + y], m[y * n + x]);
                    for z in 0..n {
                        assert!(m[x * n + z] <= m[x * n + y] + m[y * n + z] + 1e-12);
                    }
                }
            }
        }
        let e = pair_metric(GroundMetric::Euclidean, 5, 4);
        // (cell 0, up) vs (cell 1, right): one column and another action.
        assert!((e[1 + 4] - 3f64.sqrt()).abs() < 1e-12);
        let d = pair_metric(GroundMetric::Discrete, 3, 2);
        assert_eq!(d.len(), 36);
        assert_eq!(d[1], 1.0);
    }
}
