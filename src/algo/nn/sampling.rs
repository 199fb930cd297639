//! Candidate generation shared by the FISOR and SDQC deployment functions.

use burn::tensor::{Device, Tensor};

use super::diffusion::{SamplerNoise, VpSchedule};
use super::resnet::EpsNet;
use super::{host, normal, tensor2};
use crate::rng::Rng;

/// `n` candidate actions in [−1, 1] (row-major [n, ad]) by DDPM sampling from `actor` with
/// dropout off, conditioned on `cond` [n, C]; all noise from `g`.
#[allow(clippy::too_many_arguments)]
pub fn sample_candidates(
    actor: &EpsNet,
    cond: Tensor<2>,
    n: usize,
    ad: usize,
    schedule: &VpSchedule,
    noise: SamplerNoise,
    g: &mut Rng,
    device: &Device,
) -> Vec<f32> {
    let mut x = normal(n * ad, g);
    for j in (0..schedule.steps()).rev() {
        let t = tensor2(vec![j as f32; n], [n, 1], device);
        let eps = host(actor.forward(tensor2(x.clone(), [n, ad], device), cond.clone(), t, &None));
        let z = if j > 0 { normal(n * ad, g) } else { vec![0.0; n * ad] };
        schedule.ddpm_step(&mut x, &eps, &z, j, noise);
    }
    x
}

/// Maps candidate rows back to the action box and pairs each with its Q_h; returns them with
/// the index of the lowest Q_h (ties: the first).
pub fn rank_candidates(x: &[f32], q: &[f32], ad: usize, mid: &[f32], half: &[f32]) -> (Vec<(Vec<f32>, f32)>, usize) {
    let unscale = |row: &[f32]| {
        row.iter()
            .enumerate()
            .map(|(k, v)| v * half[k] + mid[k])
            .collect::<Vec<f32>>()
    };
    let candidates = (0..q.len())
        .map(|i| (unscale(&x[i * ad..(i + 1) * ad]), q[i]))
        .collect();
    (candidates, argmin(q))
}

/// Index of the largest value; ties go to the first.
pub fn argmax(values: &[f32]) -> usize {
    (0..values.len()).fold(0, |best, i| if values[i] > values[best] { i } else { best })
}

/// Index of the smallest value; ties go to the first.
pub fn argmin(values: &[f32]) -> usize {
    (0..values.len()).fold(0, |best, i| if values[i] < values[best] { i } else { best })
}
