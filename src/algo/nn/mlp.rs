//! A multilayer perceptron whose initial weights come from the job's own seeded generator
//! (not the backend's process-wide RNG, which concurrent jobs would share).

use burn::module::{Module, Param, ParamId};
use burn::nn::Linear;
use burn::tensor::activation::{mish, relu};
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;
use serde::{Deserialize, Serialize};

use crate::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Mish,
}

#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    mish: bool,
}

/// A linear layer with PyTorch's default init, U(−1/√in, 1/√in), drawn from `rng`.
pub fn linear(input: usize, output: usize, rng: &mut Rng, device: &Device) -> Linear {
    let k = 1.0 / (input as f32).sqrt();
    let w: Vec<f32> = (0..input * output).map(|_| rng.random_range(-k..k)).collect();
    let b: Vec<f32> = (0..output).map(|_| rng.random_range(-k..k)).collect();
    // Parameter ids come from the seeded generator too, so records (and their hashes) are
    // reproducible and optimizer state, keyed by id, lines up after a resume.
    let (wid, bid): (u64, u64) = (rng.random(), rng.random());
    let weight = Tensor::from_data(TensorData::new(w, [input, output]), device);
    let bias = Tensor::from_data(TensorData::new(b, [output]), device);
    Linear {
        weight: Param::initialized(ParamId::from(wid), weight).set_require_grad(true),
        bias: Some(Param::initialized(ParamId::from(bid), bias).set_require_grad(true)),
    }
}

impl Mlp {
    /// `input → hidden (× layers) → output`, activation between layers, none at the end.
    pub fn new(
        input: usize,
        hidden: usize,
        layers: usize,
        output: usize,
        act: Activation,
        rng: &mut Rng,
        device: &Device,
    ) -> Self {
        let mut dims = vec![input];
        dims.extend(std::iter::repeat_n(hidden, layers));
        dims.push(output);
        let layers = dims.windows(2).map(|w| linear(w[0], w[1], rng, device)).collect();
        Self {
            layers,
            mish: act == Activation::Mish,
        }
    }

    /// Every layer's weight divided by max(1, σ) (`nn::spectral`); `vs` holds one persistent
    /// power-iteration vector per layer. Returns the projected network and the largest σ seen.
    pub fn spectral_project(self, vs: &mut Vec<Vec<f32>>, iters: usize) -> (Self, f32) {
        vs.resize(self.layers.len(), Vec::new());
        let mut top = 0.0f32;
        let layers = self
            .layers
            .into_iter()
            .zip(vs.iter_mut())
            .map(|(l, v)| {
                let (l, s) = super::spectral::project_linear(l, v, iters);
                top = top.max(s);
                l
            })
            .collect();
        (
            Self {
                layers,
                mish: self.mish,
            },
            top,
        )
    }

    /// The weights of every layer but the output head ([in, out] each), for regularizers.
    pub fn trunk_weights(&self) -> Vec<Tensor<2>> {
        let n = self.layers.len().saturating_sub(1);
        self.layers[..n].iter().map(|l| l.weight.val()).collect()
    }

    /// A host f32 copy for the inference fast path.
    pub fn to_frozen(&self) -> super::frozen::FrozenMlp {
        super::frozen::FrozenMlp {
            layers: self.layers.iter().map(super::frozen::Dense::from_linear).collect(),
            mish: self.mish,
        }
    }

    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len().saturating_sub(1);
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(x);
            if i < last {
                x = if self.mish { mish(x) } else { relu(x) };
            }
        }
        x
    }
}
