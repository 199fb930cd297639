//! State encoders producing z on the unit sphere (SDQC App. C.2).
//!
//! MLP: s → Linear(D, H) → Mish → Linear(H, H) → Mish → Linear(H, Z) → v/max(‖v‖, 1e-12).
//! ATN: each scalar s_d → fixed Gaussian Fourier features [sin 2πs_dW_d, cos 2πs_dW_d] ∈ R^E
//! (W_d ~ N(0, σ²), one per dimension, not trained) plus a learnable positional embedding;
//! one pre-LN multi-head self-attention over the D tokens (Y = X + MHA(LN(X)), dropout on the
//! attention weights); flatten → MLP(H, H) → Z → normalize. [ASSUMPTION] choices follow the
//! docs/algorithms/sdqc.md (per-dimension W_d + positional embedding, σ = 1, single layer, no FFN).

use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::frozen::Dense;
use super::frozen::encoder::{FrozenAttention, FrozenEncoder};
use super::host;
use super::mlp::{Activation, Mlp, linear};
use super::{normal, param1, param2};
use crate::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    Mlp,
    Atn,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderShape {
    pub kind: EncoderKind,
    pub hidden: usize,
    /// Output dimension Z.
    pub z_dim: usize,
    /// ATN: heads × head_dim = embedding width E.
    pub heads: usize,
    pub head_dim: usize,
    /// ATN: dropout on attention weights (training only).
    pub dropout: f64,
    /// ATN: std of the fixed Fourier frequencies.
    pub fourier_std: f64,
}

/// v / max(‖v‖₂, 1e-12), row-wise.
pub fn unit_rows(v: Tensor<2>) -> Tensor<2> {
    let norm = v.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12);
    v / norm
}

#[derive(Module, Debug)]
pub struct Attention {
    fourier: Param<Tensor<2>>,
    position: Param<Tensor<2>>,
    norm: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

#[derive(Module, Debug)]
pub struct Encoder {
    atn: Option<Attention>,
    mlp: Mlp,
}

impl Encoder {
    pub fn new(obs_dim: usize, shape: &EncoderShape, rng: &mut Rng, device: &Device) -> Self {
        match shape.kind {
            EncoderKind::Mlp => Self {
                atn: None,
                mlp: Mlp::new(obs_dim, shape.hidden, 2, shape.z_dim, Activation::Mish, rng, device),
            },
            EncoderKind::Atn => {
                let e = shape.heads * shape.head_dim;
                let half = e / 2;
                let w: Vec<f32> = normal(obs_dim * half, rng)
                    .into_iter()
                    .map(|x| x * shape.fourier_std as f32)
                    .collect();
                let mut norm = LayerNormConfig::new(e).with_epsilon(super::LN_EPS).init(device);
                norm.gamma = param1(vec![1.0; e], rng, device);
                norm.beta = Some(param1(vec![0.0; e], rng, device));
                let atn = Attention {
                    fourier: param2(w, [obs_dim, half], rng, device),
                    position: param2(vec![0.0; obs_dim * e], [obs_dim, e], rng, device),
                    norm,
                    q: linear(e, e, rng, device),
                    k: linear(e, e, rng, device),
                    v: linear(e, e, rng, device),
                    o: linear(e, e, rng, device),
                    heads: shape.heads,
                };
                Self {
                    atn: Some(atn),
                    mlp: Mlp::new(obs_dim * e, shape.hidden, 2, shape.z_dim, Activation::Mish, rng, device),
                }
            }
        }
    }

    /// z = encoder(s) on the unit sphere. `attn_mask`: inverted-dropout mask on the attention
    /// weights, [B, heads, D, D] (None: off).
    pub fn forward(&self, s: Tensor<2>, attn_mask: Option<Tensor<4>>) -> Tensor<2> {
        let x = match &self.atn {
            None => s,
            Some(a) => a.forward(s, attn_mask),
        };
        unit_rows(self.mlp.forward(x))
    }
}

impl Encoder {
    /// A host f32 copy for the inference fast path.
    pub fn to_frozen(&self) -> FrozenEncoder {
        FrozenEncoder {
            atn: self.atn.as_ref().map(|a| {
                let [tokens, half] = a.fourier.val().dims();
                FrozenAttention {
                    tokens,
                    width: 2 * half,
                    heads: a.heads,
                    fourier: host(a.fourier.val()),
                    position: host(a.position.val()),
                    gamma: host(a.norm.gamma.val()),
                    beta: a
                        .norm
                        .beta
                        .as_ref()
                        .map_or_else(|| vec![0.0; 2 * half], |b| host(b.val())),
                    q: Dense::from_linear(&a.q),
                    k: Dense::from_linear(&a.k),
                    v: Dense::from_linear(&a.v),
                    o: Dense::from_linear(&a.o),
                    ln_eps: super::LN_EPS as f32,
                }
            }),
            mlp: self.mlp.to_frozen(),
        }
    }
}

impl Attention {
    fn forward(&self, s: Tensor<2>, attn_mask: Option<Tensor<4>>) -> Tensor<2> {
        let [b, d] = s.dims();
        let w = self.fourier.val().detach(); // fixed: no gradient reaches it
        let half = w.dims()[1];
        let e = 2 * half;
        // f[b, d, k] = 2π s[b, d] W[d, k]
        let f = s.reshape([b, d, 1]) * w.reshape([1, d, half]) * (2.0 * std::f32::consts::PI);
        let tokens = Tensor::cat(vec![f.clone().sin(), f.cos()], 2) + self.position.val().reshape([1, d, e]);
        let n = self.norm.forward(tokens.clone());
        let (h, dh) = (self.heads, e / self.heads);
        let split = |t: Tensor<3>| t.reshape([b, d, h, dh]).swap_dims(1, 2); // [B, H, D, dh]
        let (q, k, v) = (
            split(self.q.forward(n.clone())),
            split(self.k.forward(n.clone())),
            split(self.v.forward(n)),
        );
        let scores = q.matmul(k.swap_dims(2, 3)) / (dh as f64).sqrt();
        let mut att = softmax(scores, 3);
        if let Some(m) = attn_mask {
            att = att * m;
        }
        let y = att.matmul(v).swap_dims(1, 2).reshape([b, d, e]);
        let y = tokens + self.o.forward(y);
        y.reshape([b, d * e])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::nn::tensor2;
    use crate::rng::rng;

    #[test]
    fn both_encoders_give_unit_vectors_even_for_zero_input() {
        let dev = Device::flex();
        for kind in [EncoderKind::Mlp, EncoderKind::Atn] {
            let shape = EncoderShape {
                kind,
                hidden: 16,
                z_dim: 8,
                heads: 2,
                head_dim: 4,
                dropout: 0.1,
                fourier_std: 1.0,
            };
            let enc = Encoder::new(5, &shape, &mut rng(3), &dev);
            let mut inputs = vec![0.0f32; 5];
            inputs.extend(normal(15, &mut rng(4)));
            let z = host(enc.forward(tensor2(inputs, [4, 5], &dev), None));
            for row in z.chunks(8) {
                let n: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
                assert!((n - 1.0).abs() < 1e-5, "{kind:?}: norm {n}");
            }
        }
    }
}
