//! The inference fast path: trained networks copied once into plain row-major f32 buffers
//! ("frozen"), evaluated with a GEMM library and vectorized host kernels, with per-thread
//! scratch buffers that are reused from call to call. The burn modules remain the reference;
//! the golden tests hold the two within 1e-5 relative (not bitwise: different kernels and
//! summation order).
//!
//! What the burn path recomputes per call but is constant is hoisted out: the diffusion-time
//! conditioning of each sampler step (a fixed function of the step index) and the projection
//! of the candidates' shared state conditioning, so the per-step input layer is only the
//! N × A action part.

pub mod encoder;
pub mod eps;
pub mod kernels;
pub mod sample;

use std::cell::RefCell;

use burn::nn::Linear;

use super::host;
use kernels::{broadcast_rows, matmul, mish};

/// Which implementation computes served actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Engine {
    /// Frozen f32 networks, GEMM kernels, reused buffers (default).
    #[default]
    Fast,
    /// The burn modules on the configured backend (the reference).
    Burn,
}

/// A dense layer y = x·W + b, W row-major [input × output] (burn's layout).
#[derive(Debug, Clone)]
pub struct Dense {
    pub input: usize,
    pub output: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl Dense {
    pub fn from_linear(l: &Linear) -> Self {
        let [input, output] = l.weight.val().dims();
        Self {
            input,
            output,
            w: host(l.weight.val()),
            b: l.bias.as_ref().map_or_else(|| vec![0.0; output], |b| host(b.val())),
        }
    }

    /// `out = x·W + b` for `rows` rows.
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut Vec<f32>) {
        out.resize(rows * self.output, 0.0);
        broadcast_rows(out, &self.b);
        matmul(out, x, &self.w, rows, self.input, self.output, true);
    }

    /// The same for inputs `[shared, x_row]` whose first `shared.len()` columns are one row
    /// common to all rows: `shared`'s product is computed once.
    pub fn forward_shared(&self, shared: &[f32], x: &[f32], rows: usize, out: &mut Vec<f32>, tmp: &mut Vec<f32>) {
        let p = shared.len();
        tmp.resize(self.output, 0.0);
        tmp.copy_from_slice(&self.b);
        matmul(tmp, shared, &self.w[..p * self.output], 1, p, self.output, true);
        out.resize(rows * self.output, 0.0);
        broadcast_rows(out, tmp);
        matmul(
            out,
            x,
            &self.w[p * self.output..],
            rows,
            self.input - p,
            self.output,
            true,
        );
    }
}

/// An MLP with Mish or ReLU between layers and none after the last.
#[derive(Debug, Clone)]
pub struct FrozenMlp {
    pub layers: Vec<Dense>,
    pub mish: bool,
}

impl FrozenMlp {
    pub fn output(&self) -> usize {
        self.layers.last().map_or(0, |l| l.output)
    }

    fn activate(&self, v: &mut [f32]) {
        if self.mish {
            mish(v);
        } else {
            for x in v {
                *x = x.max(0.0);
            }
        }
    }

    /// `out = mlp(x)` for `rows` rows; `tmp` is scratch.
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut Vec<f32>, tmp: &mut Vec<f32>) {
        out.clear();
        out.extend_from_slice(x);
        self.run_from(0, rows, out, tmp);
    }

    /// `out = mlp([shared, x_row])` for `rows` rows (see [`Dense::forward_shared`]).
    pub fn forward_shared(&self, shared: &[f32], x: &[f32], rows: usize, out: &mut Vec<f32>, tmp: &mut Vec<f32>) {
        let Some(first) = self.layers.first() else {
            return;
        };
        first.forward_shared(shared, x, rows, out, tmp);
        if self.layers.len() > 1 {
            self.activate(out);
        }
        self.run_from(1, rows, out, tmp);
    }

    fn run_from(&self, start: usize, rows: usize, out: &mut Vec<f32>, tmp: &mut Vec<f32>) {
        let last = self.layers.len().saturating_sub(1);
        for (i, l) in self.layers.iter().enumerate().skip(start) {
            l.forward(out, rows, tmp);
            if i < last {
                self.activate(tmp);
            }
            std::mem::swap(out, tmp);
        }
    }
}

/// Reusable buffers of one thread's inference calls; they grow to the largest shapes seen and
/// are then reused, so a warm call allocates only its result.
#[derive(Debug, Default)]
pub struct Scratch {
    pub bufs: [Vec<f32>; 8],
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Runs `f` with this thread's scratch buffers (a fresh set if they are already in use).
pub fn with_scratch<R>(f: impl FnOnce(&mut Scratch) -> R) -> R {
    SCRATCH.with(|s| match s.try_borrow_mut() {
        Ok(mut s) => f(&mut s),
        Err(_) => f(&mut Scratch::default()),
    })
}
