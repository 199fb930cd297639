//! FISOR's LayerNorm residual ε-network (`ln_resnet`):
//! t → learnable Fourier features → MLP(cond, cond) with Mish; x = [a_t, s, cond] → Dense(H);
//! blocks × { r = x; dropout; LayerNorm; Dense(4H); Mish; Dense(H); x = r + x } → Mish → Dense(A).

use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::mish;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::fourier::FourierFeatures;
use super::frozen::Dense;
use super::frozen::eps::{FrozenBlock, FrozenEps};
use super::frozen::kernels::matmul;
use super::mlp::linear;
use super::{host, param1, tensor2};
use crate::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpsNetShape {
    pub hidden: usize,
    pub blocks: usize,
    /// Width of the Fourier time features (learnable, std 0.2).
    pub time_dim: usize,
    /// Width of the time-conditioning MLP.
    pub cond_dim: usize,
    pub dropout: f64,
}

#[derive(Module, Debug)]
struct Block {
    norm: LayerNorm,
    up: Linear,
    down: Linear,
}

#[derive(Module, Debug)]
pub struct EpsNet {
    time: FourierFeatures,
    cond1: Linear,
    cond2: Linear,
    input: Linear,
    blocks: Vec<Block>,
    out: Linear,
}

/// Per-forward dropout masks (one per block, [B, hidden]); `None` = dropout off.
pub type Masks = Option<Vec<Tensor<2>>>;

impl EpsNet {
    pub fn new(action_dim: usize, state_dim: usize, shape: &EpsNetShape, rng: &mut Rng, device: &Device) -> Self {
        let h = shape.hidden;
        let blocks = (0..shape.blocks)
            .map(|_| {
                let mut norm = LayerNormConfig::new(h).with_epsilon(super::LN_EPS).init(device);
                norm.gamma = param1(vec![1.0; h], rng, device);
                norm.beta = Some(param1(vec![0.0; h], rng, device));
                Block {
                    norm,
                    up: linear(h, 4 * h, rng, device),
                    down: linear(4 * h, h, rng, device),
                }
            })
            .collect();
        Self {
            time: FourierFeatures::new(shape.time_dim, 0.2, rng, device),
            cond1: linear(shape.time_dim, shape.cond_dim, rng, device),
            cond2: linear(shape.cond_dim, shape.cond_dim, rng, device),
            input: linear(action_dim + state_dim + shape.cond_dim, h, rng, device),
            blocks,
            out: linear(h, action_dim, rng, device),
        }
    }

    /// This network as it reads a raw conditioning row s when it was trained on
    /// (s − shift) ⊙ scale: the map folded into the input layer's rows of s and its bias (exact
    /// up to rounding), so whoever serves it passes s unchanged.
    pub fn fold_condition(mut self, action_dim: usize, shift: &[f32], scale: &[f32]) -> Self {
        let weight = self.input.weight.val();
        let (dims, device) = (weight.dims(), weight.device());
        let h = dims[1];
        let mut w = host(weight);
        let mut b = match &self.input.bias {
            Some(b) => host(b.val()),
            None => vec![0.0; h],
        };
        for (i, (&m, &k)) in shift.iter().zip(scale).enumerate() {
            let row = &mut w[(action_dim + i) * h..(action_dim + i + 1) * h];
            for (bj, wj) in b.iter_mut().zip(row.iter_mut()) {
                *wj *= k;
                *bj -= m * *wj;
            }
        }
        self.input.weight = Param::initialized(self.input.weight.id, tensor2(w, dims, &device));
        self.input.bias = self
            .input
            .bias
            .map(|p| Param::initialized(p.id, Tensor::from_data(TensorData::new(b, [h]), &device)));
        self
    }

    pub fn blocks(&self) -> usize {
        self.blocks.len()
    }

    pub fn hidden(&self) -> usize {
        self.input.weight.val().dims()[1]
    }

    /// ε prediction for noisy actions `a_t` [B, A], conditioning `s` [B, D], step `t` [B, 1].
    pub fn forward(&self, a_t: Tensor<2>, s: Tensor<2>, t: Tensor<2>, masks: &Masks) -> Tensor<2> {
        let cond = self.cond2.forward(mish(self.cond1.forward(self.time.forward(t))));
        let mut x = self.input.forward(Tensor::cat(vec![a_t, s, cond], 1));
        for (i, b) in self.blocks.iter().enumerate() {
            let r = x.clone();
            if let Some(m) = masks {
                x = x * m[i].clone();
            }
            x = b.down.forward(mish(b.up.forward(b.norm.forward(x))));
            x = r + x;
        }
        self.out.forward(mish(x))
    }
}

impl EpsNet {
    /// A host f32 copy for the inference fast path, for a sampler with `steps` steps: the
    /// time conditioning of every step t = 0 … steps−1 is evaluated here once (by this burn
    /// module) and folded into a per-step input bias.
    pub fn to_frozen(&self, steps: usize) -> FrozenEps {
        let device = self.input.weight.val().device();
        let [inp, hidden] = self.input.weight.val().dims();
        let cd = self.cond2.weight.val().dims()[1];
        let act_dim = self.out.weight.val().dims()[1];
        let state_dim = inp - act_dim - cd;
        let t = tensor2((0..steps).map(|j| j as f32).collect(), [steps, 1], &device);
        let cond = host(self.cond2.forward(mish(self.cond1.forward(self.time.forward(t)))));
        let input = Dense::from_linear(&self.input);
        let split = (act_dim + state_dim) * hidden;
        let step_bias = cond
            .chunks(cd)
            .map(|c| {
                let mut b = input.b.clone();
                matmul(&mut b, c, &input.w[split..], 1, cd, hidden, true);
                b
            })
            .collect();
        FrozenEps {
            act_dim,
            state_dim,
            hidden,
            w_in: input.w[..split].to_vec(),
            step_bias,
            blocks: self
                .blocks
                .iter()
                .map(|b| FrozenBlock {
                    gamma: host(b.norm.gamma.val()),
                    beta: b
                        .norm
                        .beta
                        .as_ref()
                        .map_or_else(|| vec![0.0; hidden], |v| host(v.val())),
                    up: Dense::from_linear(&b.up),
                    down: Dense::from_linear(&b.down),
                })
                .collect(),
            out: Dense::from_linear(&self.out),
            ln_eps: super::LN_EPS as f32,
        }
    }
}

/// Dropout masks for a batch of `rows`, drawn from `rng`.
pub fn masks(net_blocks: usize, rows: usize, hidden: usize, p: f64, rng: &mut Rng, device: &Device) -> Masks {
    if p <= 0.0 {
        return None;
    }
    Some(
        (0..net_blocks)
            .map(|_| tensor2(super::dropout_mask(rows * hidden, p, rng), [rows, hidden], device))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Tensor};

    use super::{EpsNet, EpsNetShape};
    use crate::algo::nn::{host, normal, tensor2};
    use crate::rng::rng;

    #[test]
    fn a_folded_condition_map_reads_raw_rows_as_the_net_read_standardized_ones() {
        let (ad, sd, rows) = (2, 3, 5);
        let shape = EpsNetShape {
            hidden: 16,
            blocks: 2,
            time_dim: 8,
            cond_dim: 8,
            dropout: 0.0,
        };
        let device = Device::flex();
        let mut g = rng(3);
        let net = EpsNet::new(ad, sd, &shape, &mut g, &device);
        let (shift, scale) = ([0.5f32, -0.2, 0.0], [20.0f32, 4.0, 1.0]);
        let raw: Vec<f32> = normal(rows * sd, &mut g).iter().map(|x| 0.5 + 0.05 * x).collect();
        let standardized: Vec<f32> = raw
            .chunks(sd)
            .flat_map(|r| {
                r.iter()
                    .zip(&shift)
                    .zip(&scale)
                    .map(|((x, m), k)| (x - m) * k)
                    .collect::<Vec<_>>()
            })
            .collect();
        let a = || tensor2(normal(rows * ad, &mut rng(4)), [rows, ad], &device);
        let t = || tensor2(vec![0.0, 1.0, 2.0, 3.0, 4.0], [rows, 1], &device);
        let s = |v: &Vec<f32>| -> Tensor<2> { tensor2(v.clone(), [rows, sd], &device) };
        let want = host(net.forward(a(), s(&standardized), t(), &None));
        let folded = net.fold_condition(ad, &shift, &scale);
        let got = host(folded.forward(a(), s(&raw), t(), &None));
        let worst = want.iter().zip(&got).map(|(w, g)| (w - g).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "folded net differs by {worst}");
        assert!(
            want.iter().any(|&w| w.abs() > 1e-3),
            "a net that outputs zeros proves nothing"
        );
    }
}
