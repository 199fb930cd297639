//! SDQC's Q-supervised contrastive loss (Eq. 5) computed in the minibatch as
//! docs/algorithms/sdqc.md spells out. The distance d(s_i, s_j) = max_k |Q̃(z̄_j, a_ik) − Q̃(z̄_i, a_ik)| over the anchor's
//! behaviour actions comes from the target networks and is a constant (no gradient reaches the
//! Q heads); Γ = exp(−d/η); the positive is the nearest neighbour (argmax Γ — the paper's
//! "argmin" is a typo), the negatives are weighted by 1 − Γ, temperature ν.

use burn::tensor::{Device, Tensor};

use crate::algo::nn::tensor2;

/// Distances and the chosen positives for `anchors` (indices into the M subset rows).
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbourhood {
    /// [I, M] row-major.
    pub d: Vec<f32>,
    pub positives: Vec<usize>,
    pub m: usize,
}

/// From the Q grid `qg[i][k][j]` = Q̃(z̄_j, a_{anchor i, k}) ([I·K·M] row-major) computes
/// d[i, j] = max_k |qg[i,k,j] − qg[i,k,idx_i]| and p[i] = argmin_{j ≠ idx_i} d[i, j] (ties:
/// lowest index).
pub fn neighbourhood(qg: &[f32], anchors: &[usize], k: usize, m: usize) -> Neighbourhood {
    let i_n = anchors.len();
    let mut d = vec![0.0f32; i_n * m];
    let mut positives = Vec::with_capacity(i_n);
    for (i, &a) in anchors.iter().enumerate() {
        for kk in 0..k {
            let row = &qg[(i * k + kk) * m..(i * k + kk + 1) * m];
            let own = row[a];
            for j in 0..m {
                let v = (row[j] - own).abs();
                if v > d[i * m + j] {
                    d[i * m + j] = v;
                }
            }
        }
        let p = (0..m)
            .filter(|&j| j != a)
            .fold(None, |best: Option<usize>, j| match best {
                Some(b) if d[i * m + b] <= d[i * m + j] => Some(b),
                _ => Some(j),
            });
        positives.push(p.unwrap_or(a));
    }
    Neighbourhood { d, positives, m }
}

/// The Q grid input for the distances, into `out`: rows (i, k, j) = [z̄_j, a_{anchor i, k}] for
/// the I anchors, their K behaviour actions (`beh` [rows × K × A]) and the M subset states.
#[allow(clippy::too_many_arguments)]
pub fn q_grid_input(
    zbar: &[f32],
    beh: &[f32],
    anchors: &[usize],
    m: usize,
    k: usize,
    zd: usize,
    ad: usize,
    out: &mut Vec<f32>,
) {
    out.clear();
    out.reserve(anchors.len() * k * m * (zd + ad));
    for &i in anchors {
        for kk in 0..k {
            let act = &beh[(i * k + kk) * ad..(i * k + kk + 1) * ad];
            for j in 0..m {
                out.extend_from_slice(&zbar[j * zd..(j + 1) * zd]);
                out.extend_from_slice(act);
            }
        }
    }
}

/// The contrastive loss L_θ (mean over anchors) for online embeddings `z` [M, Z] of the subset.
pub fn contrastive_loss(
    z: Tensor<2>,
    anchors: &[usize],
    nb: &Neighbourhood,
    eta: f64,
    nu: f64,
    device: &Device,
) -> Tensor<1> {
    let (i_n, m) = (anchors.len(), nb.m);
    // Constant offsets: log Γ at the positive, log(1 − Γ + ε) at negatives, −∞ at the anchor.
    let mut offset = vec![0.0f32; i_n * m];
    let mut onehot = vec![0.0f32; i_n * m];
    for (i, &a) in anchors.iter().enumerate() {
        for j in 0..m {
            let gamma = (-(nb.d[i * m + j] as f64) / eta).exp();
            offset[i * m + j] = if j == a {
                -1e9
            } else if j == nb.positives[i] {
                onehot[i * m + j] = 1.0;
                (-(nb.d[i * m + j] as f64) / eta) as f32
            } else {
                (1.0 - gamma + 1e-8).ln() as f32
            };
        }
    }
    let idx = Tensor::<1, burn::tensor::Int>::from_data(
        burn::tensor::TensorData::new(anchors.iter().map(|&a| a as i64).collect::<Vec<_>>(), [i_n]),
        device,
    );
    let za = z.clone().select(0, idx);
    let sim = za.matmul(z.transpose()) / nu; // [I, M]
    let logits = sim + tensor2(offset, [i_n, m], device);
    let mx = logits.clone().max_dim(1).detach();
    let lse = ((logits.clone() - mx.clone()).exp().sum_dim(1)).log() + mx;
    let pos = (logits * tensor2(onehot, [i_n, m], device)).sum_dim(1);
    (lse - pos).mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::nn::encoder::unit_rows;
    use crate::algo::nn::{host, normal};
    use crate::rng::rng;

    fn loss_of(z: &[f32], m: usize, zd: usize, anchors: &[usize], nb: &Neighbourhood) -> f32 {
        let dev = Device::flex();
        let zt = unit_rows(tensor2(z.to_vec(), [m, zd], &dev));
        contrastive_loss(zt, anchors, nb, 1.0, 0.1, &dev).into_scalar::<f32>()
    }

    #[test]
    fn neighbourhood_has_zero_self_distance_and_a_positive_other_than_the_anchor() {
        // I = 2 anchors, K = 2 actions, M = 4 states.
        let qg: Vec<f32> = normal(2 * 2 * 4, &mut rng(1));
        let nb = neighbourhood(&qg, &[1, 3], 2, 4);
        assert_eq!(nb.d[1], 0.0);
        assert_eq!(nb.d[4 + 3], 0.0);
        assert!(nb.positives[0] != 1 && nb.positives[1] != 3);
        // The positive is the closest other state.
        let best = (0..4)
            .filter(|&j| j != 1)
            .min_by(|a, b| nb.d[*a].partial_cmp(&nb.d[*b]).unwrap())
            .unwrap();
        assert_eq!(nb.positives[0], best);
    }

    #[test]
    fn loss_is_non_negative_vanishes_without_negatives_and_falls_as_the_positive_approaches() {
        let (m, zd) = (5, 4);
        let z = normal(m * zd, &mut rng(2));
        let qg = normal(3 * m, &mut rng(3)); // I = 1, K = 3
        let nb = neighbourhood(&qg, &[0], 3, m);
        let l = loss_of(&z, m, zd, &[0], &nb);
        assert!(l >= 0.0, "{l}");
        // Γ = 1 for every other state (d = 0): negatives vanish, L ≈ 0.
        let all_close = Neighbourhood {
            d: vec![0.0; m],
            positives: vec![1],
            m,
        };
        assert!(loss_of(&z, m, zd, &[0], &all_close) < 1e-4);
        // Move the positive's embedding toward the anchor's: the loss decreases.
        let p = nb.positives[0];
        let mut closer = z.clone();
        for k in 0..zd {
            closer[p * zd + k] = 0.5 * z[p * zd + k] + 0.5 * z[k];
        }
        assert!(loss_of(&closer, m, zd, &[0], &nb) < l);
    }

    #[test]
    fn gradient_reaches_embeddings_only() {
        let dev = Device::flex().autodiff();
        let (m, zd) = (4, 3);
        let z = tensor2(normal(m * zd, &mut rng(5)), [m, zd], &dev).require_grad();
        let nb = neighbourhood(&normal(2 * m, &mut rng(6)), &[2], 2, m);
        let loss = contrastive_loss(unit_rows(z.clone()), &[2], &nb, 1.0, 0.1, &dev);
        let grads = loss.backward();
        let g = z.grad(&grads).map(host).unwrap_or_default();
        assert_eq!(g.len(), m * zd);
        assert!(g.iter().any(|v| *v != 0.0));
        // The distances are plain host numbers: nothing else can receive a gradient.
        assert!(nb.d.iter().all(|v| v.is_finite()));
    }
}
