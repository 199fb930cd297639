//! Tabular DualDICE (Nachum et al. 2019), the stage-B ratio estimator of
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

/// Neural DICE ratio estimators on feature vectors of (s, a), ν (critic) and ζ (ratio) as ReLU
/// MLPs, each with its own Adam and gradients of one loss reaching only its own variables:
///
/// - DualDICE (dice_rl `neural_dual_dice.py`, f(x) = x²/2 so f*(x) = x²/2; γ < 1 only):
///   residual = ν(s,a) − γ·E_{a'∼π}ν(s',a'); ζ minimizes ½ζ² − residual·ζ (so ζ → residual =
///   d^π_γ/d^D); ν minimizes −(½ζ² − residual·ζ) − (1−γ)·E_{s0, a0∼π}ν(s0,a0).
/// - GradientDICE (Zhang et al. 2020; also γ = 1): min over τ = ζ, max over f = ν
///   and a scalar u of (1−γ)f(s0,a0) + γτ·f(s',a') − τ·f(s,a) − ½f(s,a)² + λ_n(uτ − u − ½u²);
///   the normalization term makes E_D[τ] = 1, so it needs no initial-state term at γ = 1.
/// - Normalized DICE (dice_rl `neural_dice.py`, the unified estimator with the
///   configuration its README finds best: zero reward, primal regularizer 0, dual regularizer 1,
///   norm regularizer λ_n, ζ = out² ≥ 0, f(x) = x²/2): residual = γ·E_{a'∼π}ν(s',a') − ν(s,a) −
///   λ_n·λ; ζ minimizes −ζ·residual + ½ζ², ν minimizes (1−γ)·E ν(s0,a0) + ζ·residual, and the
///   scalar λ minimizes λ_n·λ·(1 − ζ), which drives E_D[ζ] to 1 (works at γ = 1). ζ's side is
///   strongly convex, which is what keeps this descent–ascent stable where GradientDICE's is not.
pub mod neural {
    use burn::module::{Module, Param, ParamId};
    use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
    use burn::tensor::{Device, Tensor, TensorData};
    use rand::RngExt;
    use serde::{Deserialize, Serialize};

    use crate::algo::TrainError;
    use crate::algo::checkpoint;
    use crate::algo::nn::fasttrain::learner::load_burn_optimizer;
    use crate::algo::nn::mlp::{Activation, Mlp};
    use crate::algo::nn::{host, tensor2};
    use crate::rng::{Rng, rng};

    /// One transition: features of (s, a); the next pairs (s', a') with π(a'|s') as weights.
    #[derive(Debug, Clone)]
    pub struct Transition {
        pub x: Vec<f32>,
        pub next: Vec<(Vec<f32>, f32)>,
    }

    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "kebab-case")]
    pub enum Estimator {
        DualDice,
        GradientDice,
        NormalizedDice,
    }

    impl Estimator {
        /// ζ's learning rate relative to ν's when the config leaves it open: GradientDICE runs
        /// two-timescale (0.1), which keeps it stable; the others use one rate.
        pub fn default_zeta_lr_scale(self) -> f64 {
            if self == Self::GradientDice { 0.1 } else { 1.0 }
        }
    }

    #[derive(Debug, Clone, Copy)]
    pub struct Settings {
        pub estimator: Estimator,
        pub gamma: f64,
        pub hidden: usize,
        pub steps: u64,
        pub batch: usize,
        pub lr: f64,
        /// λ_n of GradientDICE's / normalized DICE's normalization term (unused by DualDICE).
        pub norm_weight: f64,
        /// ζ's learning rate relative to ν's: below 1 makes the descent–ascent two-timescale
        /// (the ascending critic nearly best-responds), which is what keeps GradientDICE stable.
        pub zeta_lr_scale: f64,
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

    /// ν with a scalar: GradientDICE's u, normalized DICE's λ (one optimizer for both).
    #[derive(Module, Debug)]
    struct Critic {
        nu: Mlp,
        u: Param<Tensor<1>>,
    }

    /// A resumable estimator: the networks, their optimizers and the batch generator.
    pub struct Learner {
        s: Settings,
        dim: usize,
        dev: Device,
        g: Rng,
        critic: Critic,
        zeta: Mlp,
        opt_nu: ModuleOptimizer,
        opt_zeta: ModuleOptimizer,
        /// Steps taken.
        pub step: u64,
    }

    /// Losses of one step (for progress reports).
    #[derive(Debug, Clone, Copy)]
    pub struct StepLosses {
        pub zeta: f64,
        pub nu: f64,
    }

    impl Learner {
        /// Fresh networks for features of length `dim`, on the autodiff form of `device`.
        pub fn new(s: Settings, dim: usize, device: &Device) -> Self {
            let dev = device.clone().autodiff();
            let mut g: Rng = rng(s.seed);
            let nu = Mlp::new(dim, s.hidden, 2, 1, Activation::Relu, &mut g, &dev);
            let zeta = Mlp::new(dim, s.hidden, 2, 1, Activation::Relu, &mut g, &dev);
            // u's id comes from the seed, not `g`, so DualDICE draws the same batches as before u existed.
            let u = Param::initialized(
                ParamId::from(s.seed ^ 0x0067_7261_6469_6365),
                Tensor::from_data(TensorData::new(vec![0.0f32], [1]), &dev),
            )
            .set_require_grad(true);
            Self {
                s,
                dim,
                dev,
                g,
                critic: Critic { nu, u },
                zeta,
                opt_nu: AdamConfig::new().init(),
                opt_zeta: AdamConfig::new().init(),
                step: 0,
            }
        }

        /// One minibatch step of both players on `data` with initial pairs `initial`.
        pub fn step(&mut self, data: &[Transition], initial: &[Transition]) -> StepLosses {
            let (s, dim, dev) = (self.s, self.dim, self.dev.clone());
            let g = &mut self.g;
            let batch: Vec<&Transition> = (0..s.batch).map(|_| &data[g.random_range(0..data.len())]).collect();
            let starts: Vec<&Transition> = (0..s.batch)
                .map(|_| &initial[g.random_range(0..initial.len())])
                .collect();
            let x = stack(&batch.iter().map(|t| &t.x[..]).collect::<Vec<_>>(), dim, &dev);
            let nu = &self.critic.nu;
            let nu_sa = nu.forward(x.clone());
            let nu_next = expected(nu, &batch, dim, &dev);
            let nu0 = expected(nu, &starts, dim, &dev);
            let out = self.zeta.forward(x);
            let z = if s.estimator == Estimator::NormalizedDice {
                out.powi_scalar(2)
            } else {
                out
            };
            let (zeta_loss, nu_loss) = match s.estimator {
                Estimator::DualDice => {
                    let residual = nu_sa - nu_next * s.gamma;
                    // ζ's step: ν's residual as a constant; ν's step: ζ as a constant.
                    let zl = (z.clone().powi_scalar(2) * 0.5 - residual.clone().detach() * z.clone()).mean();
                    let nl = (z.clone().detach().powi_scalar(2) * -0.5 + residual * z.detach()).mean()
                        - nu0.mean() * (1.0 - s.gamma);
                    (zl, nl)
                }
                Estimator::GradientDice => {
                    let [n, _] = z.dims();
                    let u = self.critic.u.val().reshape([1, 1]).expand([n, 1]);
                    // τ descends the τ-terms of L with f and u constant.
                    let coef = nu_next.clone().detach() * s.gamma - nu_sa.clone().detach()
                        + u.clone().detach() * s.norm_weight;
                    let zl = (z.clone() * coef).mean();
                    // f and u ascend L with τ constant.
                    let zd = z.detach();
                    let l = nu0.mean() * (1.0 - s.gamma)
                        + (zd.clone() * (nu_next * s.gamma - nu_sa.clone()) - nu_sa.powi_scalar(2) * 0.5
                            + (u.clone() * zd - u.clone() - u.powi_scalar(2) * 0.5) * s.norm_weight)
                            .mean();
                    (zl, l.neg())
                }
                Estimator::NormalizedDice => {
                    let [n, _] = z.dims();
                    let lam = self.critic.u.val().reshape([1, 1]).expand([n, 1]);
                    // λ enters ν's residual as a constant; it learns only from its own loss.
                    let residual = nu_next * s.gamma - nu_sa - lam.clone().detach() * s.norm_weight;
                    let zl = (z.clone().powi_scalar(2) * 0.5 - z.clone() * residual.clone().detach()).mean();
                    let zd = z.detach();
                    let nl = nu0.mean() * (1.0 - s.gamma)
                        + (zd.clone() * residual).mean()
                        + (lam * (zd.neg() + 1.0)).mean() * s.norm_weight;
                    (zl, nl)
                }
            };
            let losses = StepLosses {
                zeta: f64::from(zeta_loss.clone().into_scalar::<f32>()),
                nu: f64::from(nu_loss.clone().into_scalar::<f32>()),
            };
            let gz = GradientsParams::from_grads(zeta_loss.backward(), &self.zeta);
            let gn = GradientsParams::from_grads(nu_loss.backward(), &self.critic);
            self.zeta = self.opt_zeta.step(s.lr * s.zeta_lr_scale, self.zeta.clone(), gz);
            self.critic = self.opt_nu.step(s.lr, self.critic.clone(), gn);
            self.step += 1;
            losses
        }

        /// ζ at every `query` feature vector (inference device, in chunks).
        pub fn query(&self, query: &[&[f32]], device: &Device) -> Vec<f32> {
            let plain = self.zeta.valid();
            let squared = self.s.estimator == Estimator::NormalizedDice;
            let mut out = Vec::with_capacity(query.len());
            for chunk in query.chunks(4096) {
                let z = plain.forward(stack(chunk, self.dim, device));
                out.extend(host(if squared { z.powi_scalar(2) } else { z }));
            }
            out
        }

        /// The learner's state as a checkpoint.
        pub fn encode(&self) -> Result<Vec<u8>, TrainError> {
            let c = checkpoint::module_bytes(&self.critic)?;
            let z = checkpoint::module_bytes(&self.zeta)?;
            let on = self.opt_nu.into_bytes().map_err(compute)?;
            let oz = self.opt_zeta.into_bytes().map_err(compute)?;
            checkpoint::encode(
                &(self.step, &self.g),
                &[
                    ("critic", &c[..]),
                    ("zeta", &z[..]),
                    ("opt_nu", &on[..]),
                    ("opt_zeta", &oz[..]),
                ],
            )
        }

        /// Restores a state written by [`Learner::encode`] into a learner built with the same settings.
        pub fn decode(mut self, bytes: &[u8]) -> Result<Self, TrainError> {
            let ((step, g), blobs): ((u64, Rng), _) = checkpoint::decode(bytes)?;
            let b = |name| checkpoint::blob(&blobs, name);
            self.critic = checkpoint::load_module(self.critic, b("critic")?)?;
            self.zeta = checkpoint::load_module(self.zeta, b("zeta")?)?;
            self.opt_nu = load_burn_optimizer(self.opt_nu, b("opt_nu")?, "opt_nu")?;
            self.opt_zeta = load_burn_optimizer(self.opt_zeta, b("opt_zeta")?, "opt_zeta")?;
            self.step = step;
            self.g = g;
            Ok(self)
        }
    }

    fn compute(e: impl std::fmt::Display) -> TrainError {
        TrainError::Compute(e.to_string())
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
        let dim = data.first().map_or(0, |t| t.x.len());
        let mut l = Learner::new(*s, dim, device);
        let init: Vec<Transition> = initial
            .iter()
            .map(|next| Transition {
                x: Vec::new(),
                next: next.clone(),
            })
            .collect();
        for _ in 0..s.steps {
            l.step(data, &init);
        }
        let q: Vec<&[f32]> = query.iter().map(|q| &q[..]).collect();
        l.query(&q, device)
    }
}
