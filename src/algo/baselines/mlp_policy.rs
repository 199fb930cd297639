//! The runtime of an MLP policy artifact (behaviour cloning, neural COPO's Gaussian actors):
//! here rather than in `policy` so that a trainer can evaluate the very policy it is about to
//! hand over (`copo::served`); `policy::runtime` serves it.

use burn::tensor::Device;
use serde_json::Value;

use super::bc::Encoding;
use super::fqi::argmax;
use super::mlp_serving::{GaussianMode, GaussianSpec, MlpServing, Squash};
use crate::algo::artifact::{self, ArtifactError};
use crate::algo::nn::gaussian_actor::{MAX_COMPONENTS, actor_outputs, component_log_densities};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::nn::{host, tensor2};
use crate::dataset::Space;
use crate::rng::rng;

/// An MLP policy: behaviour cloning (deterministic), or a Gaussian actor (neural COPO) whose
/// network emits [μ, raw log σ] — or a mixture of K such components behind K logits — and which
/// is served as tanh(μ) or clip(μ) (deterministic mode; a mixture's densest component's μ)
/// or sampled with the call's seed (stochastic mode).
pub struct BcRuntime {
    device: Device,
    net: Mlp,
    encoding: Encoding,
    gaussian: Option<GaussianSpec>,
    /// A mixture actor's cost gate: η_g and Q̂_c(s, a) (`copo::episodes::fit_cost_gate`).
    cost_gate: Option<(f64, Mlp)>,
}

// What the runtime reads from the serving block's Gaussian head (the spec is the one type the
// trainer writes and the runtime loads).
impl GaussianSpec {
    fn stochastic(&self) -> bool {
        self.mode == GaussianMode::Stochastic
    }

    /// u → the box by clipping (a clipped-Gaussian actor) instead of tanh.
    fn clip(&self) -> bool {
        self.squash == Squash::Clip
    }

    /// The (μ, raw log σ) the action is drawn from: the one Gaussian's, or a mixture's
    /// component — in deterministic mode the one whose mean the mixture makes most likely (the
    /// behaviour the data weights most at this state, where the mixture's mean would average
    /// opposite ones), in stochastic mode one drawn by its probability.
    ///
    /// With a cost gate (`costs` = η_g·Q̂_c(s, a_j) per component) the deterministic mode takes
    /// the component of the largest log density minus its cost, and the stochastic mode draws
    /// component j with probability ∝ w_j·exp(−η_g·Q̂_c(s, a_j)): the mixture tilted by the
    /// cost the data's behaviour met after that action.
    fn component<'a>(
        &self,
        v: &'a [f32],
        ad: usize,
        costs: Option<&[f64]>,
        g: &mut crate::rng::Rng,
    ) -> (&'a [f32], &'a [f32]) {
        let k = self.components;
        if k <= 1 {
            return (&v[..ad], &v[ad..2 * ad]);
        }
        let cost = |j: usize| costs.map_or(0.0, |c| c[j]);
        let pick = if self.stochastic() {
            use rand::RngExt;
            let logits: Vec<f64> = (0..k).map(|j| f64::from(v[j]) - cost(j)).collect();
            let top = logits.iter().fold(f64::NEG_INFINITY, |m, x| m.max(*x));
            let p: Vec<f64> = logits.iter().map(|x| (x - top).exp()).collect();
            draw_index(&p, g.random::<f64>() * p.iter().sum::<f64>())
        } else {
            let dens = component_log_densities(v, ad, k, self.log_std_min, self.log_std_max);
            argmax(&dens.iter().enumerate().map(|(j, d)| d - cost(j)).collect::<Vec<_>>())
        };
        (
            &v[k + pick * ad..k + (pick + 1) * ad],
            &v[k + (k + pick) * ad..k + (k + pick + 1) * ad],
        )
    }
}

impl BcRuntime {
    /// The runtime of an artifact's serving block and weight files (before it is written: the
    /// trainer evaluates the policy it is about to hand over).
    pub fn from_serving(serving: &Value, files: &[(String, Vec<u8>)], device: &Device) -> Result<Self, ArtifactError> {
        let spec: MlpServing = artifact::serving(serving)?;
        let invalid = |m: String| Err(ArtifactError::Serving(m));
        let gaussian = match spec.network.gaussian {
            None => None,
            Some(g) if !(1..=MAX_COMPONENTS).contains(&g.components) => {
                return invalid(format!(
                    "`network.gaussian.components`: {} is outside 1..={MAX_COMPONENTS}",
                    g.components
                ));
            }
            g => g,
        };
        let encoding = spec.encoding;
        if gaussian.is_some() && !matches!(encoding.action_space, Space::Box { .. }) {
            return invalid("a Gaussian actor needs a box action space".into());
        }
        let outputs = match gaussian {
            Some(gs) => actor_outputs(encoding.output_dim(), gs.components),
            None => encoding.output_dim(),
        };
        let net = &spec.network;
        let mlp = Mlp::new(
            encoding.input_dim(),
            net.hidden,
            net.layers,
            outputs,
            net.activation,
            &mut rng(0),
            device,
        );
        let cost_gate = match spec.cost_gate {
            None => None,
            Some(_) if gaussian.is_none_or(|g| g.components <= 1) => {
                return invalid("`cost_gate` needs a mixture actor (gaussian.components >= 2)".into());
            }
            Some(cg) if !(cg.eta.is_finite() && cg.eta >= 0.0) => {
                return invalid(format!("`cost_gate.eta`: {} must be a number >= 0", cg.eta));
            }
            Some(cg) => {
                let q = Mlp::new(
                    encoding.input_dim() + encoding.output_dim(),
                    cg.hidden,
                    cg.layers,
                    1,
                    Activation::Relu,
                    &mut rng(0),
                    device,
                );
                Some((cg.eta, artifact::load(files, "cost_q.bpk", q)?))
            }
        };
        Ok(Self {
            cost_gate,
            device: device.clone(),
            net: artifact::load(files, "policy.bpk", mlp)?,
            encoding,
            gaussian,
        })
    }

    /// Whether `act` samples (a stochastic Gaussian actor) rather than returning one action
    /// per observation.
    pub fn is_stochastic(&self) -> bool {
        self.gaussian.is_some_and(|g| g.stochastic())
    }

    pub fn act(&self, obs: &[f32], g: &mut crate::rng::Rng) -> Vec<f32> {
        let mut x = Vec::new();
        self.encoding.encode(obs, &mut x);
        let mut out = self
            .net
            .forward(tensor2(x.clone(), [1, self.encoding.input_dim()], &self.device));
        if let Some(gs) = self.gaussian {
            // u = μ (+ σ·ε when stochastic); tanh(u), or clip(u), is mapped into the action box.
            let ad = self.encoding.output_dim();
            let v = host(out);
            let costs = self.cost_gate.as_ref().map(|(eta, q)| {
                // Q̂_c at each component's served action, in the network's unit box.
                let k = gs.components;
                let mut xs = Vec::with_capacity(k * (x.len() + ad));
                for j in 0..k {
                    xs.extend_from_slice(&x);
                    xs.extend(
                        v[k + j * ad..k + (j + 1) * ad]
                            .iter()
                            .map(|m| if gs.clip() { m.clamp(-1.0, 1.0) } else { m.tanh() }),
                    );
                }
                let qs = host(q.forward(tensor2(xs, [k, x.len() + ad], &self.device)));
                qs.iter().map(|q| eta * f64::from(*q)).collect::<Vec<f64>>()
            });
            let (mu, raw) = gs.component(&v, ad, costs.as_deref(), g);
            let eps = if gs.stochastic() {
                crate::algo::nn::normal(ad, g)
            } else {
                vec![0.0; ad]
            };
            let u: Vec<f32> = (0..ad)
                .map(|k| {
                    let log_std = gs.log_std_min + 0.5 * (gs.log_std_max - gs.log_std_min) * (raw[k].tanh() + 1.0);
                    mu[k] + log_std.exp() * eps[k]
                })
                .collect();
            if gs.clip() {
                return self.encoding.from_unit_box(&u);
            }
            out = tensor2(u, [1, ad], &self.device);
        }
        match self.encoding.action_space {
            Space::Discrete { .. } => {
                let v = host(out);
                vec![crate::algo::fisor::argmin(&v.iter().map(|x| -x).collect::<Vec<_>>()) as f32]
            }
            Space::Box { .. } => host(self.encoding.squash(out)),
        }
    }
}

/// The first index whose cumulative weight exceeds `x` (x in [0, Σ weights)); the last one when
/// rounding leaves x at or past the total.
pub fn draw_index(weights: &[f64], x: f64) -> usize {
    let mut acc = 0.0;
    for (i, w) in weights.iter().enumerate() {
        acc += w;
        if x < acc {
            return i;
        }
    }
    weights.len().saturating_sub(1)
}
