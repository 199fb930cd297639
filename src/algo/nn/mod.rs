//! Network building blocks. Every parameter (and parameter id) is drawn from the job's seeded
//! generator, and dropout masks are drawn on the host from it too, so nothing depends on a
//! backend's process-wide RNG.

pub mod diffusion;
pub mod ema;
pub mod encoder;
pub mod fasttrain;
pub mod fourier;
pub mod frozen;
pub mod gaussian_actor;
pub mod mlp;
pub mod probe;
pub mod resnet;
pub mod sampling;
pub mod spectral;

use burn::module::{Param, ParamId};
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;

use crate::rng::Rng;

/// LayerNorm ε of every network here (the burn modules and their frozen copies).
pub const LN_EPS: f64 = 1e-6;

/// A trainable 1-D parameter with a seeded id.
pub fn param1(values: Vec<f32>, rng: &mut Rng, device: &Device) -> Param<Tensor<1>> {
    let n = values.len();
    Param::initialized(
        ParamId::from(rng.random::<u64>()),
        Tensor::from_data(TensorData::new(values, [n]), device),
    )
    .set_require_grad(true)
}

/// A trainable 2-D parameter with a seeded id.
pub fn param2(values: Vec<f32>, shape: [usize; 2], rng: &mut Rng, device: &Device) -> Param<Tensor<2>> {
    Param::initialized(
        ParamId::from(rng.random::<u64>()),
        Tensor::from_data(TensorData::new(values, shape), device),
    )
    .set_require_grad(true)
}

/// Uploads host values as a tensor of `shape`.
pub fn tensor2(values: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Reads a tensor back to the host.
pub fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default()
}

/// Standard normal samples.
pub fn normal(n: usize, rng: &mut Rng) -> Vec<f32> {
    use rand_distr::{Distribution, StandardNormal};
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

/// An inverted-dropout mask (1/(1-p) kept, 0 dropped) drawn on the host.
pub fn dropout_mask(n: usize, p: f64, rng: &mut Rng) -> Vec<f32> {
    let mut out = Vec::with_capacity(n);
    fill_dropout_mask(&mut out, n, p, rng);
    out
}

/// [`dropout_mask`] into a reused buffer (the same draws, so the same mask).
pub fn fill_dropout_mask(out: &mut Vec<f32>, n: usize, p: f64, rng: &mut Rng) {
    let keep = (1.0 - p) as f32;
    out.clear();
    out.extend((0..n).map(|_| if rng.random::<f64>() < p { 0.0 } else { 1.0 / keep }));
}
