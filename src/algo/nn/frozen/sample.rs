//! Candidate generation on the fast path: the same DDPM loop with the same noise draws, in the
//! same order, from the same generator as `nn::sampling::sample_candidates`. All noise is drawn
//! up front (x_T, then z for steps T−1 … 1), which lets the candidates — independent rows — be
//! split across threads for large networks without changing any draw.

use rand_distr::{Distribution, StandardNormal};

use super::eps::FrozenEps;
use super::{Scratch, with_scratch};
use crate::algo::nn::diffusion::{SamplerNoise, VpSchedule};
use crate::rng::Rng;

/// Networks with at least this many weights split their candidates across threads (below it
/// the hand-off costs more than it saves; measured in `warden bench act`).
pub const SPLIT_MIN_WEIGHTS: usize = 1 << 20;

/// A pool of its own for the candidate split, so served actions never queue behind training
/// work (burn-flex runs its parallel kernels on rayon's global pool).
fn split_pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .thread_name(|i| format!("warden-infer-{i}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// The noise of one sampling call: rows of x_T, then one block per step j = T−1 … 1.
fn draw_noise(n: usize, ad: usize, steps: usize, g: &mut Rng) -> Vec<f32> {
    (0..n * ad * steps.max(1))
        .map(|_| -> f32 { StandardNormal.sample(g) })
        .collect()
}

/// Runs the reverse chain for candidate rows `rows` (x is those rows only).
#[allow(clippy::too_many_arguments)]
fn chain(
    actor: &FrozenEps,
    s_proj: &[f32],
    noise: &[f32],
    n: usize,
    rows: std::ops::Range<usize>,
    schedule: &VpSchedule,
    kind: SamplerNoise,
    x: &mut [f32],
    scratch: &mut Scratch,
) {
    let ad = actor.act_dim;
    let m = rows.len();
    let block = |b: usize| &noise[b * n * ad + rows.start * ad..b * n * ad + rows.end * ad];
    x.copy_from_slice(block(0));
    let steps = schedule.steps();
    let zero = vec![0.0f32; m * ad];
    for j in (0..steps).rev() {
        actor.forward(x, s_proj, j, m, scratch);
        // z for step j (> 0) is block T − j of the draws.
        let z = if j > 0 { block(steps - j) } else { &zero[..] };
        schedule.ddpm_step(x, &scratch.bufs[0], z, j, kind);
    }
}

/// `n` candidates in [−1, 1] (row-major [n × A]) from `actor` conditioned on the one row
/// `cond`, written to `x`; with `threads` > 1 and a large network the rows are split.
#[allow(clippy::too_many_arguments)]
pub fn sample_candidates(
    actor: &FrozenEps,
    cond: &[f32],
    n: usize,
    schedule: &VpSchedule,
    kind: SamplerNoise,
    g: &mut Rng,
    threads: usize,
    x: &mut Vec<f32>,
    scratch: &mut Scratch,
) {
    let ad = actor.act_dim;
    let mut s_proj = Vec::new();
    actor.project_state(cond, &mut s_proj);
    let noise = draw_noise(n, ad, schedule.steps(), g);
    x.clear();
    x.resize(n * ad, 0.0);
    if threads > 1 && n >= 2 && actor.weights() >= SPLIT_MIN_WEIGHTS {
        let half = n / 2;
        let (lo, hi) = x.split_at_mut(half * ad);
        let a = || with_scratch(|s| chain(actor, &s_proj, &noise, n, 0..half, schedule, kind, lo, s));
        let b = || with_scratch(|s| chain(actor, &s_proj, &noise, n, half..n, schedule, kind, hi, s));
        match split_pool() {
            Some(pool) => {
                pool.join(a, b);
            }
            None => {
                rayon::join(a, b);
            }
        }
    } else {
        chain(actor, &s_proj, &noise, n, 0..n, schedule, kind, x, scratch);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::nn::resnet::{EpsNet, EpsNetShape};
    use crate::rng::rng;
    use burn::tensor::Device;

    #[test]
    fn splitting_candidates_across_threads_changes_nothing() {
        // Paper-size ε-network (3 blocks × 256, ×4 expansion): large enough to split.
        let shape = EpsNetShape {
            hidden: 256,
            blocks: 3,
            time_dim: 64,
            cond_dim: 128,
            dropout: 0.0,
        };
        let net = EpsNet::new(2, 32, &shape, &mut rng(4), &Device::flex()).to_frozen(5);
        assert!(net.weights() >= SPLIT_MIN_WEIGHTS);
        let schedule = VpSchedule::new(5);
        let cond: Vec<f32> = (0..32).map(|i| (i as f32 * 0.3).sin()).collect();
        let run = |threads: usize| {
            let mut x = Vec::new();
            let mut g = rng(77);
            with_scratch(|s| {
                sample_candidates(
                    &net,
                    &cond,
                    16,
                    &schedule,
                    SamplerNoise::Beta,
                    &mut g,
                    threads,
                    &mut x,
                    s,
                )
            });
            x
        };
        let (one, two) = (run(1), run(2));
        assert_eq!(one.len(), 32);
        for (a, b) in one.iter().zip(&two) {
            assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{a} vs {b}");
        }
    }
}
