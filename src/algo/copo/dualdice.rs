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

/// Neural DualDICE (dice_rl `neural_dual_dice.py`, f(x) = x²/2 so f*(x) = x²/2) on feature
/// vectors of (s, a): ν and ζ are ReLU MLPs;
///   residual = ν(s,a) − γ·E_{a'∼π}ν(s',a'),
///   ζ minimizes ½ζ² − residual·ζ (so ζ → residual = d^π_γ/d^D),
///   ν minimizes −(½ζ² − residual·ζ) − (1−γ)·E_{s0, a0∼π}ν(s0,a0),
/// each with its own Adam, gradients of one loss reaching only its own network.
pub mod neural {
    use burn::module::Module;
    use burn::optim::{AdamConfig, GradientsParams};
    use burn::tensor::{Device, Tensor};
    use rand::RngExt;

    use crate::algo::nn::mlp::{Activation, Mlp};
    use crate::algo::nn::{host, tensor2};
    use crate::rng::{Rng, rng};

    /// One transition: features of (s, a); the next pairs (s', a') with π(a'|s') as weights.
    #[derive(Debug, Clone)]
    pub struct Transition {
        pub x: Vec<f32>,
        pub next: Vec<(Vec<f32>, f32)>,
    }

    #[derive(Debug, Clone, Copy)]
    pub struct Settings {
        pub gamma: f64,
        pub hidden: usize,
        pub steps: u64,
        pub batch: usize,
        pub lr: f64,
        pub seed: u64,
    }

    /// Stacks features and π-weighted next features of a batch.
    fn stack(rows: &[&[f32]], dim: usize, dev: &Device) -> Tensor<2> {
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        tensor2(flat, [rows.len(), dim], dev)
    }

    /// E_{a'∼π}ν(s',a') per transition, from all next pairs in one forward.
    fn expected(nu: &Mlp, ts: &[&Transition], dim: usize, dev: &Device) -> Tensor<2> {
        let rows: Vec<&[f32]> = ts.iter().flat_map(|t| t.next.iter().map(|(x, _)| &x[..])).collect();
        let w: Vec<f32> = ts.iter().flat_map(|t| t.next.iter().map(|(_, p)| *p)).collect();
        let per = ts.first().map_or(1, |t| t.next.len().max(1));
        let n = ts.len();
        let v = nu.forward(stack(&rows, dim, dev)) * tensor2(w, [n * per, 1], dev);
        v.reshape([n, per]).sum_dim(1)
    }

    /// Trains ν, ζ on `data` with initial pairs `initial` (features, π-weights as in `next`)
    /// and returns ζ at every `query` feature vector.
    pub fn estimate(
        data: &[Transition],
        initial: &[Vec<(Vec<f32>, f32)>],
        query: &[Vec<f32>],
        s: &Settings,
        device: &Device,
    ) -> Vec<f32> {
        let dev = device.clone().autodiff();
        let dim = data.first().map_or(0, |t| t.x.len());
        let mut g: Rng = rng(s.seed);
        let mut nu = Mlp::new(dim, s.hidden, 2, 1, Activation::Relu, &mut g, &dev);
        let mut zeta = Mlp::new(dim, s.hidden, 2, 1, Activation::Relu, &mut g, &dev);
        let (mut opt_nu, mut opt_zeta) = (AdamConfig::new().init(), AdamConfig::new().init());
        let init: Vec<Transition> = initial
            .iter()
            .map(|next| Transition {
                x: Vec::new(),
                next: next.clone(),
            })
            .collect();
        for _ in 0..s.steps {
            let batch: Vec<&Transition> = (0..s.batch).map(|_| &data[g.random_range(0..data.len())]).collect();
            let starts: Vec<&Transition> = (0..s.batch).map(|_| &init[g.random_range(0..init.len())]).collect();
            let x = stack(&batch.iter().map(|t| &t.x[..]).collect::<Vec<_>>(), dim, &dev);
            let residual = nu.forward(x.clone()) - expected(&nu, &batch, dim, &dev) * s.gamma;
            let nu0 = expected(&nu, &starts, dim, &dev);
            let z = zeta.forward(x);
            // ζ's step: ν's residual as a constant.
            let zeta_loss = (z.clone().powi_scalar(2) * 0.5 - residual.clone().detach() * z.clone()).mean();
            let gz = GradientsParams::from_grads(zeta_loss.backward(), &zeta);
            // ν's step: ζ as a constant.
            let nu_loss = (z.clone().detach().powi_scalar(2) * -0.5 + residual * z.detach()).mean()
                - nu0.mean() * (1.0 - s.gamma);
            let gn = GradientsParams::from_grads(nu_loss.backward(), &nu);
            zeta = opt_zeta.step(s.lr, zeta, gz);
            nu = opt_nu.step(s.lr, nu, gn);
        }
        let plain = zeta.valid();
        let q: Vec<&[f32]> = query.iter().map(|q| &q[..]).collect();
        host(plain.forward(stack(&q, dim, device)))
    }
}
