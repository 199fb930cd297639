//! Candidate generation on the fast path: the same DDPM loop, noise draws in the same order
//! from the same generator as `nn::sampling::sample_candidates`.

use super::eps::FrozenEps;
use super::{Scratch, with_scratch};
use crate::algo::nn::diffusion::{SamplerNoise, VpSchedule};
use crate::rng::Rng;
use rand_distr::{Distribution, StandardNormal};

fn fill_normal(buf: &mut Vec<f32>, n: usize, g: &mut Rng) {
    buf.clear();
    buf.extend((0..n).map(|_| -> f32 { StandardNormal.sample(g) }));
}

/// `n` candidates in [−1, 1] (row-major [n × A]) from `actor` conditioned on the one row
/// `cond`, written to `x`.
#[allow(clippy::too_many_arguments)]
pub fn sample_candidates(
    actor: &FrozenEps,
    cond: &[f32],
    n: usize,
    schedule: &VpSchedule,
    noise: SamplerNoise,
    g: &mut Rng,
    x: &mut Vec<f32>,
    scratch: &mut Scratch,
) {
    let ad = actor.act_dim;
    let mut s_proj = std::mem::take(&mut scratch.bufs[4]);
    let mut z = std::mem::take(&mut scratch.bufs[5]);
    actor.project_state(cond, &mut s_proj);
    fill_normal(x, n * ad, g);
    for j in (0..schedule.steps()).rev() {
        actor.forward(x, &s_proj, j, n, scratch);
        if j > 0 {
            fill_normal(&mut z, n * ad, g);
        } else {
            z.clear();
            z.resize(n * ad, 0.0);
        }
        schedule.ddpm_step(x, &scratch.bufs[0], &z, j, noise);
    }
    scratch.bufs[4] = s_proj;
    scratch.bufs[5] = z;
}

/// [`sample_candidates`] on this thread's scratch buffers.
pub fn sample(
    actor: &FrozenEps,
    cond: &[f32],
    n: usize,
    schedule: &VpSchedule,
    noise: SamplerNoise,
    g: &mut Rng,
) -> Vec<f32> {
    let mut x = Vec::with_capacity(n * actor.act_dim);
    with_scratch(|s| sample_candidates(actor, cond, n, schedule, noise, g, &mut x, s));
    x
}
