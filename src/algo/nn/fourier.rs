//! Time features for diffusion networks.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

use super::{normal, param2};
use crate::rng::Rng;

/// FISOR's learnable Fourier features: W ∈ R^{half×1} ~ N(0, std²) (trainable);
/// f = 2π·t·Wᵀ; output [cos f, sin f] (cos first), width 2·half.
#[derive(Module, Debug)]
pub struct FourierFeatures {
    w: Param<Tensor<2>>,
}

impl FourierFeatures {
    pub fn new(out: usize, std: f32, rng: &mut Rng, device: &Device) -> Self {
        let half = out / 2;
        let w: Vec<f32> = normal(half, rng).into_iter().map(|v| v * std).collect();
        Self {
            w: param2(w, [1, half], rng, device),
        }
    }

    /// `t`: [B, 1] → [B, 2·half].
    pub fn forward(&self, t: Tensor<2>) -> Tensor<2> {
        let f = t.matmul(self.w.val()) * (2.0 * std::f32::consts::PI);
        Tensor::cat(vec![f.clone().cos(), f.sin()], 1)
    }
}
