//! Spectral-norm projection of a ReLU MLP (docs/algorithms/copo.md): after every optimizer step
//! each weight W is divided by max(1, σ(W)), σ estimated by power iteration with a persistent
//! vector per layer. ReLU is 1-Lipschitz, so Lip(g) ≤ Π σ_l ≤ 1 with respect to the Euclidean
//! metric on the input features — the Kantorovich critic's constraint, enforced as a hard
//! bound with first-order autodiff only.

use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::{Tensor, TensorData};

use crate::algo::nn::host;

fn norm(v: &[f32]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// σ(W) for W row-major [rows × cols] by `iters` power iterations from `v` (length `cols`,
/// updated in place so the next call starts where this one ended).
pub fn top_singular_value(w: &[f32], rows: usize, cols: usize, v: &mut Vec<f32>, iters: usize) -> f32 {
    if v.len() != cols || norm(v) == 0.0 {
        // A fixed, non-degenerate start (deterministic).
        *v = (0..cols).map(|j| 1.0 + 0.1 * (j % 7) as f32).collect();
    }
    let mut u = vec![0.0f32; rows];
    let mut sigma = 0.0;
    for _ in 0..iters.max(1) {
        for (i, ui) in u.iter_mut().enumerate() {
            *ui = (0..cols).map(|j| w[i * cols + j] * v[j]).sum();
        }
        let nu = norm(&u).max(1e-12);
        u.iter_mut().for_each(|x| *x /= nu);
        for (j, vj) in v.iter_mut().enumerate() {
            *vj = (0..rows).map(|i| w[i * cols + j] * u[i]).sum();
        }
        sigma = norm(v);
        let nv = sigma.max(1e-12);
        v.iter_mut().for_each(|x| *x /= nv);
    }
    sigma
}

/// Projects one linear layer; returns the σ estimate before projection.
pub fn project_linear(l: Linear, v: &mut Vec<f32>, iters: usize) -> (Linear, f32) {
    let w = l.weight.val();
    let [rows, cols] = w.dims();
    let sigma = top_singular_value(&host(w), rows, cols, v, iters);
    if sigma <= 1.0 {
        return (l, sigma);
    }
    let Linear { weight, bias } = l;
    let weight = rescale(weight, 1.0 / sigma);
    (Linear { weight, bias }, sigma)
}

/// The parameter scaled by `k`, as a fresh leaf with the same id (optimizer state is keyed by
/// it) that still requires gradients.
fn rescale(p: Param<Tensor<2>>, k: f32) -> Param<Tensor<2>> {
    let id = p.id;
    let t = p.val();
    let [r, c] = t.dims();
    let device = t.device();
    let values: Vec<f32> = host(t).into_iter().map(|x| x * k).collect();
    Param::initialized(id, Tensor::from_data(TensorData::new(values, [r, c]), &device)).set_require_grad(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::nn::mlp::{Activation, Mlp};
    use crate::algo::nn::{normal, tensor2};
    use crate::rng::rng;
    use burn::tensor::Device;

    #[test]
    fn power_iteration_finds_the_top_singular_value() {
        // diag(3, 1) rotated: σ = 3.
        let (c, s) = (0.6f32, 0.8f32);
        let w = [3.0 * c, -s, 3.0 * s, c];
        let mut v = Vec::new();
        let sigma = top_singular_value(&w, 2, 2, &mut v, 50);
        assert!((sigma - 3.0).abs() < 1e-4, "{sigma}");
    }

    /// T14: a random MLP after projection has empirical Lipschitz constant ≤ 1 + 1e-3 on 10k
    /// random pairs (and it was well above 1 before).
    #[test]
    fn projected_mlp_is_one_lipschitz() {
        let dev = Device::flex();
        let mut g = rng(9);
        let (input, n) = (5usize, 10_000usize);
        let mlp = Mlp::new(input, 32, 2, 1, Activation::Relu, &mut g, &dev);
        let xs = normal(2 * n * input, &mut g);
        let lip = |m: &Mlp| {
            let y = host(m.forward(tensor2(xs.clone(), [2 * n, input], &dev)));
            (0..n)
                .map(|k| {
                    let (a, b) = (
                        &xs[2 * k * input..(2 * k + 1) * input],
                        &xs[(2 * k + 1) * input..(2 * k + 2) * input],
                    );
                    let d: f32 = a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum::<f32>().sqrt();
                    (y[2 * k] - y[2 * k + 1]).abs() / d.max(1e-6)
                })
                .fold(0.0f32, f32::max)
        };
        let before = lip(&mlp);
        let mut vs = vec![Vec::new(); 3];
        let (projected, sigma) = mlp.spectral_project(&mut vs, 100);
        assert!(sigma > 1.0, "largest σ before projection {sigma}");
        let after = lip(&projected);
        assert!(after <= 1.0 + 1e-3, "Lipschitz after projection {after}");
        // The random init has per-layer σ > 1 on these widths, so the projection had work to do.
        assert!(before > after, "before {before}, after {after}");
    }
}
