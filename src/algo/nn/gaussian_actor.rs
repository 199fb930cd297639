//! The Gaussian actors over an action box scaled to [−1, 1] (COPO's dual and weighted-BC
//! actors, the episode projection's, the MLP baselines' served mixtures): their output layout,
//! sampling, densities and the losses that fit them to data.

use burn::tensor::Tensor;
use burn::tensor::activation::{log_softmax, softplus};
use serde::{Deserialize, Serialize};

use super::mlp::Mlp;

/// The actor's distribution over the action box (scaled to [−1, 1]).
///
/// Behaviour data is often recorded after clipping to the box (hazard-nav: 26 % of the thrust
/// and 19 % of the turn values sit exactly on a bound). A tanh-Gaussian has no mass there:
/// its likelihood sees a bound as atanh(±0.999) = ±3.8, so saturated actions dominate the
/// fitted mean and the actor over-commits to them. The clipped (censored) Gaussian is the
/// model of such data — a = clip(u), u ~ N(μ, σ) — and counts a bound as the mass
/// P(u ≥ 1) (or P(u ≤ −1)), the Tobit likelihood; it serves clip(μ + σ·ε), or clip(μ).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorDistribution {
    TanhGaussian,
    ClippedGaussian,
}

/// How weighted behaviour cloning fits the actor to d*'s actions.
///
/// The likelihood fits the distribution, whose mean follows the data's mode where the data
/// piles up on a bound; the squared error (BC's own loss) fits the served mean action to the
/// weighted conditional mean of the data's actions, and σ by the likelihood at that mean
/// (μ held fixed there), so the stochastic mode remains a fitted distribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorFit {
    Likelihood,
    SquaredError,
}

/// a = tanh(μ + σ·ε) and log π(a|s) for the actor's outputs (AlgaeDICE's log σ squashing into
/// [−5, 2]; the stable tanh correction 2(log 2 − u − softplus(−2u))).
pub(crate) fn sample(actor: &Mlp, s: Tensor<2>, eps: Tensor<2>, ad: usize) -> (Tensor<2>, Tensor<2>) {
    let (mu, log_std) = heads(actor, s, ad);
    let u = mu + log_std.clone().exp() * eps.clone();
    let gauss = eps.powi_scalar(2) * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let squash = (u.clone().neg() - softplus(u.clone() * -2.0, 1.0) + std::f64::consts::LN_2) * 2.0;
    let logp = (gauss - squash).sum_dim(1);
    (u.tanh(), logp)
}

/// The actor's (μ, log σ) per action dimension; log σ ∈ [−5, 2] (the manifest's bounds).
pub(crate) fn heads(actor: &Mlp, s: Tensor<2>, ad: usize) -> (Tensor<2>, Tensor<2>) {
    let out = actor.forward(s);
    let [b, _] = out.dims();
    let mu = out.clone().slice([0..b, 0..ad]);
    (mu, bounded_log_std(out.slice([0..b, ad..2 * ad])))
}

/// The most components a mixture actor may have.
pub const MAX_COMPONENTS: usize = 16;

/// log σ ∈ [−5, 2] from the network's raw output (the manifest's `log_std_min` / `log_std_max`).
fn bounded_log_std(raw: Tensor<2>) -> Tensor<2> {
    (raw.tanh() + 1.0) * 3.5 - 5.0
}

/// The actor network's output width: [μ | raw log σ] for one Gaussian, and for a mixture of K
/// [K logits | K·ad means | K·ad raw log σ] (component k's block at k·ad).
pub fn actor_outputs(ad: usize, components: usize) -> usize {
    if components <= 1 {
        2 * ad
    } else {
        components * (1 + 2 * ad)
    }
}

/// log of the whole mixture's density at each component's mean, before the squash (up to the
/// constant (2π)^(−ad/2)), from a mixture actor's raw output `v` (the `actor_outputs` layout,
/// log σ bounded to [lo, hi]). Its argmax is the deterministic mode's component: taking the
/// heaviest component instead would let a mode the fit split over two lose to a lighter one.
pub fn component_log_densities(v: &[f32], ad: usize, k: usize, lo: f32, hi: f32) -> Vec<f64> {
    let log_std = |j: usize, d: usize| f64::from(lo + 0.5 * (hi - lo) * (v[k + (k + j) * ad + d].tanh() + 1.0));
    let mu = |j: usize, d: usize| f64::from(v[k + j * ad + d]);
    let top = v[..k].iter().fold(f32::NEG_INFINITY, |m, x| m.max(*x));
    let log_z = v[..k].iter().map(|x| f64::from(x - top).exp()).sum::<f64>().ln();
    // log Σ_i w_i·N(μ_j; μ_i, σ_i).
    let score = |j: usize| {
        let terms: Vec<f64> = (0..k)
            .map(|i| {
                let log_w = f64::from(v[i] - top) - log_z;
                log_w
                    + (0..ad)
                        .map(|d| {
                            let z = (mu(j, d) - mu(i, d)) / log_std(i, d).exp();
                            -0.5 * z * z - log_std(i, d)
                        })
                        .sum::<f64>()
            })
            .collect();
        let m = terms.iter().fold(f64::NEG_INFINITY, |a, b| a.max(*b));
        m + terms.iter().map(|t| (t - m).exp()).sum::<f64>().ln()
    };
    (0..k).map(score).collect()
}

/// log π(a|s) of a mixture actor: log Σ_k softmax(logits)_k · π_k(a|s), each component a
/// `dist` over the box (log-sum-exp, shifted by the row's largest term).
fn mixture_log_density(dist: ActorDistribution, out: Tensor<2>, a: Tensor<2>, ad: usize, k: usize) -> Tensor<2> {
    let [b, _] = out.dims();
    let parts: Vec<Tensor<2>> = (0..k)
        .map(|j| {
            let mu = out.clone().slice([0..b, k + j * ad..k + (j + 1) * ad]);
            let raw = out.clone().slice([0..b, k + (k + j) * ad..k + (k + j + 1) * ad]);
            log_density(dist, mu, bounded_log_std(raw), a.clone())
        })
        .collect();
    let joint = log_softmax(out.slice([0..b, 0..k]), 1) + Tensor::cat(parts, 1);
    let top = joint.clone().max_dim(1).detach();
    top.clone() + (joint - top.expand([b, k])).exp().sum_dim(1).log()
}

/// log π(a|s) of actions a under the distribution with heads (μ, log σ): for the
/// tanh-Gaussian a ∈ (−1, 1); for the clipped Gaussian a ∈ [−1, 1], the Gaussian density
/// inside the box and the censored mass P(u ≥ 1) / P(u ≤ −1) on a bound.
fn log_density(dist: ActorDistribution, mu: Tensor<2>, log_std: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    match dist {
        ActorDistribution::TanhGaussian => {
            let a = a.clamp(-0.999, 0.999);
            // atanh(a) = ½·ln((1 + a)/(1 − a))
            let u = ((a.clone() + 1.0) / (a.clone().neg() + 1.0)).log() * 0.5;
            let z = (u - mu) / log_std.clone().exp();
            let gauss = z.powi_scalar(2) * -0.5 - log_std - half_ln_2pi;
            let jac = (a.powi_scalar(2).neg() + 1.0 + 1e-6).log();
            (gauss - jac).sum_dim(1)
        }
        ActorDistribution::ClippedGaussian => {
            let std = log_std.clone().exp();
            let z = (a.clone() - mu.clone()) / std.clone();
            let inside = z.powi_scalar(2) * -0.5 - log_std - half_ln_2pi;
            // How far the bound lies beyond μ, in σ: P(u ≥ 1) = ½·erfc((1 − μ)/(σ√2)).
            let upper = log_half_erfc((mu.clone().neg() + 1.0) / std.clone() * std::f64::consts::FRAC_1_SQRT_2);
            let lower = log_half_erfc((mu + 1.0) / std * std::f64::consts::FRAC_1_SQRT_2);
            const EDGE: f64 = 1.0 - 1e-5;
            let at_upper = a.clone().greater_equal_elem(EDGE);
            let at_lower = a.lower_equal_elem(-EDGE);
            inside
                .mask_where(at_upper, upper)
                .mask_where(at_lower, lower)
                .sum_dim(1)
        }
    }
}

/// ln(½·erfc(x)), stable for large x (where 1 − erf underflows): the asymptotic series
/// erfc(x) ≈ exp(−x²)/(x√π)·(1 − 1/(2x²) + 3/(4x⁴)) beyond x = 3, where both forms are
/// within 0.3 % (f32's 1 − erf there, the series' next term).
fn log_half_erfc(x: Tensor<2>) -> Tensor<2> {
    let near = x.clone().clamp_max(3.0);
    let direct = (near.erf().neg() + 1.0).clamp_min(1e-30).log() - std::f64::consts::LN_2;
    let far = x.clone().clamp_min(3.0);
    let x2 = far.clone().powi_scalar(2);
    let series = (x2.clone().recip() * -0.5 + x2.clone().powi_scalar(2).recip() * 0.75 + 1.0).log();
    let asym = x2.neg() - far.log() - 0.5 * std::f64::consts::PI.ln() + series - std::f64::consts::LN_2;
    direct.mask_where(x.greater_elem(3.0), asym)
}

/// log π(a|s) under the configured distribution (the tests' check of `log_density`).
#[cfg(test)]
fn likelihood(dist: ActorDistribution, actor: &Mlp, s: Tensor<2>, a: Tensor<2>, ad: usize) -> Tensor<2> {
    let (mu, log_std) = heads(actor, s, ad);
    log_density(dist, mu, log_std, a)
}

pub(crate) fn fit_loss(
    dist: ActorDistribution,
    fit: ActorFit,
    components: usize,
    actor: &Mlp,
    s: Tensor<2>,
    a: Tensor<2>,
    ad: usize,
) -> Tensor<2> {
    if components > 1 {
        // `NeuralConfig::check` allows a mixture only with the likelihood fit.
        return mixture_log_density(dist, actor.forward(s), a, ad, components).neg();
    }
    let (mu, log_std) = heads(actor, s, ad);
    match fit {
        ActorFit::Likelihood => log_density(dist, mu, log_std, a).neg(),
        ActorFit::SquaredError => {
            // The deterministic mode's action: tanh(μ), or clip(μ) — fitted on μ itself, which
            // the box's targets keep inside the box, since the clip has no gradient outside.
            let mean = match dist {
                ActorDistribution::TanhGaussian => mu.clone().tanh(),
                ActorDistribution::ClippedGaussian => mu.clone(),
            };
            let se = (mean - a.clone()).powi_scalar(2).sum_dim(1);
            se - log_density(dist, mu.detach(), log_std, a)
        }
    }
}

#[cfg(test)]
mod tests {
    use statrs::distribution::{Continuous, ContinuousCDF, Normal};

    use burn::module::Module;
    use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
    use burn::tensor::Device;

    use super::*;
    use crate::algo::nn::mlp::Activation;
    use crate::algo::nn::{host, normal, tensor2};
    use crate::rng::rng;

    /// A 1-D actor with `k` components fitted to the 4,000 actions `a` at one state (input 1),
    /// 500 per step, Adam at 1e-2; returned on the plain device.
    fn fit_at_one_state(a: &[f32], dist: ActorDistribution, how: ActorFit, k: usize, steps: usize) -> Mlp {
        let dev = Device::flex().autodiff();
        let mut actor = Mlp::new(1, 16, 1, actor_outputs(1, k), Activation::Relu, &mut rng(5), &dev);
        let mut optim: ModuleOptimizer = AdamConfig::new().init();
        for step in 0..steps {
            let batch = a[(step % 8) * 500..(step % 8 + 1) * 500].to_vec();
            let s = tensor2(vec![1.0; 500], [500, 1], &dev);
            let loss = fit_loss(dist, how, k, &actor, s, tensor2(batch, [500, 1], &dev), 1).mean();
            let grads = GradientsParams::from_grads(loss.backward(), &actor);
            actor = optim.step(1e-2, actor, grads);
        }
        actor.valid()
    }

    #[test]
    fn the_clipped_likelihood_is_the_density_inside_and_the_censored_mass_on_a_bound() {
        let dev = Device::flex();
        let actor = Mlp::new(3, 8, 1, 4, Activation::Relu, &mut rng(7), &dev);
        // Rows: both inside, upper + inside, lower + upper, inside + lower.
        let s: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
        let a = vec![0.3, -0.7, 1.0, 0.2, -1.0, 1.0, 0.9, -1.0];
        let lp = host(likelihood(
            ActorDistribution::ClippedGaussian,
            &actor,
            tensor2(s.clone(), [4, 3], &dev),
            tensor2(a.clone(), [4, 2], &dev),
            2,
        ));
        let (mu, log_std) = heads(&actor, tensor2(s, [4, 3], &dev), 2);
        let (mu, log_std) = (host(mu), host(log_std));
        for r in 0..4 {
            let mut want = 0.0;
            for k in 0..2 {
                let n = Normal::new(f64::from(mu[r * 2 + k]), f64::from(log_std[r * 2 + k]).exp()).unwrap();
                let x = f64::from(a[r * 2 + k]);
                want += match x {
                    1.0 => n.sf(1.0).ln(),
                    -1.0 => n.cdf(-1.0).ln(),
                    _ => n.ln_pdf(x),
                };
            }
            assert!(
                (f64::from(lp[r]) - want).abs() < 1e-3 * want.abs().max(1.0),
                "row {r}: {} vs {want}",
                lp[r]
            );
        }
        // ln ½erfc beyond the switch at 3 against statrs, to 0.3 %.
        let x = vec![-2.0f32, 0.5, 2.9, 3.1, 6.0, 12.0];
        let got = host(log_half_erfc(tensor2(x.clone(), [1, 6], &dev)));
        let std = Normal::standard();
        for (x, g) in x.iter().zip(&got) {
            let want = std.sf(f64::from(*x) * std::f64::consts::SQRT_2).ln();
            assert!(
                (f64::from(*g) - want).abs() < 3e-3 * want.abs().max(1.0),
                "x {x}: {g} vs {want}"
            );
        }
    }

    #[test]
    fn the_clipped_gaussian_recovers_the_action_before_clipping() {
        // a = clip(0.8 + 0.3·ε): 25 % of the actions sit on the bound 1.
        let mut g = rng(3);
        let a: Vec<f32> = normal(4000, &mut g)
            .iter()
            .map(|e| (0.8 + 0.3 * e).clamp(-1.0, 1.0))
            .collect();
        let fit = |dist: ActorDistribution, how: ActorFit| {
            let actor = fit_at_one_state(&a, dist, how, 1, 600);
            let (mu, log_std) = heads(&actor, tensor2(vec![1.0], [1, 1], &Device::flex()), 1);
            (f64::from(host(mu)[0]), f64::from(host(log_std)[0]).exp())
        };
        let (mu, std) = fit(ActorDistribution::ClippedGaussian, ActorFit::Likelihood);
        assert!(
            (mu - 0.8).abs() < 0.03 && (std - 0.3).abs() < 0.03,
            "clipped: μ {mu}, σ {std}"
        );
        // The tanh-Gaussian reads the bound as atanh(0.999) = 3.8: its mean action tanh(μ)
        // overshoots the data's mean (≈ 0.74) toward the bound.
        let (mu_t, _) = fit(ActorDistribution::TanhGaussian, ActorFit::Likelihood);
        let data_mean = a.iter().map(|x| f64::from(*x)).sum::<f64>() / a.len() as f64;
        assert!(
            mu_t.tanh() > data_mean + 0.05,
            "tanh-Gaussian: tanh(μ) {} vs data mean {data_mean}",
            mu_t.tanh()
        );
        // The squared error puts the served mean action on the data's mean for either
        // distribution, and still fits a spread.
        let (mu_se, std_se) = fit(ActorDistribution::TanhGaussian, ActorFit::SquaredError);
        assert!(
            (mu_se.tanh() - data_mean).abs() < 0.02 && std_se > 0.05,
            "tanh-Gaussian, squared error: tanh(μ) {}, σ {std_se} vs data mean {data_mean}",
            mu_se.tanh()
        );
        let (mu_sc, std_sc) = fit(ActorDistribution::ClippedGaussian, ActorFit::SquaredError);
        assert!(
            (mu_sc - data_mean).abs() < 0.02 && std_sc > 0.2,
            "clipped, squared error: μ {mu_sc}, σ {std_sc} vs data mean {data_mean}"
        );
    }
    #[test]
    fn the_mixture_likelihood_is_the_weighted_sum_of_its_components() {
        use statrs::distribution::Normal;
        let dev = Device::flex();
        let (k, ad) = (3, 2);
        let actor = Mlp::new(3, 8, 1, actor_outputs(ad, k), Activation::Relu, &mut rng(11), &dev);
        let s: Vec<f32> = (0..12).map(|i| (i as f32 * 0.53).cos() * 2.0).collect();
        let a = vec![0.3, -0.7, 1.0, 0.2, -1.0, 1.0, 0.9, -1.0];
        let out = host(actor.forward(tensor2(s.clone(), [4, 3], &dev)));
        let got = host(mixture_log_density(
            ActorDistribution::ClippedGaussian,
            actor.forward(tensor2(s, [4, 3], &dev)),
            tensor2(a.clone(), [4, 2], &dev),
            ad,
            k,
        ));
        let width = actor_outputs(ad, k);
        for r in 0..4 {
            let v: Vec<f64> = out[r * width..(r + 1) * width].iter().map(|x| f64::from(*x)).collect();
            let z: f64 = v[..k].iter().map(|l| l.exp()).sum();
            let mut want = 0.0;
            for j in 0..k {
                let mut density = v[j].exp() / z;
                for d in 0..ad {
                    let mu = v[k + j * ad + d];
                    let log_std = ((v[k + (k + j) * ad + d]).tanh() + 1.0) * 3.5 - 5.0;
                    let n = Normal::new(mu, log_std.exp()).unwrap();
                    let x = f64::from(a[r * ad + d]);
                    density *= match x {
                        1.0 => n.sf(1.0),
                        -1.0 => n.cdf(-1.0),
                        _ => n.pdf(x),
                    };
                }
                want += density;
            }
            let want = want.ln();
            assert!(
                (f64::from(got[r]) - want).abs() < 1e-3 * want.abs().max(1.0),
                "row {r}: {} vs {want}",
                got[r]
            );
        }
    }

    #[test]
    fn a_mixture_actor_keeps_two_opposite_behaviours_apart_where_one_gaussian_averages_them() {
        // 70 % of the actions near +0.6, 30 % near −0.6, at one state.
        let mut g = rng(4);
        let a: Vec<f32> = normal(4000, &mut g)
            .iter()
            .enumerate()
            .map(|(i, e)| if i % 10 < 7 { 0.6 } else { -0.6 } + 0.05 * e)
            .collect();
        let fit = |how: ActorFit, k: usize| {
            let actor = fit_at_one_state(&a, ActorDistribution::ClippedGaussian, how, k, 800);
            host(actor.forward(tensor2(vec![1.0], [1, 1], &Device::flex())))
        };
        let one = fit(ActorFit::SquaredError, 1);
        assert!((one[0] - 0.24).abs() < 0.03, "one Gaussian's mean: {}", one[0]);
        let (k, v) = (3, fit(ActorFit::Likelihood, 3));
        let z: f32 = v[..k].iter().map(|l| l.exp()).sum();
        let weights: Vec<f32> = v[..k].iter().map(|l| l.exp() / z).collect();
        let top = crate::algo::baselines::fqi::argmax(&component_log_densities(&v, 1, k, -5.0, 2.0));
        // The mass near each mode, however the components split it.
        let near = |m: f32| {
            (0..k)
                .filter(|j| (v[k + j] - m).abs() < 0.1)
                .map(|j| weights[j])
                .sum::<f32>()
        };
        assert!(
            (v[k + top] - 0.6).abs() < 0.05,
            "densest component at {} ({weights:?}, {v:?})",
            v[k + top]
        );
        assert!(
            (near(0.6) - 0.7).abs() < 0.05 && (near(-0.6) - 0.3).abs() < 0.05,
            "{weights:?}, {v:?}"
        );
    }
}
