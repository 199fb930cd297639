//! `nn::mlp::Mlp` over a slice of a flat parameter vector: forward keeping activations, and
//! backward to the parameters and (optionally) the input.

use super::eps::{Lin, dense, dense_back};
use crate::algo::nn::frozen::kernels::{mish, mish_grad};

/// Offsets of an MLP's layers (weight [i × o], bias [o] each, burn's visit order).
#[derive(Debug, Clone)]
pub struct MlpLayout {
    layers: Vec<Lin>,
    mish: bool,
}

/// Activations of one forward, reused from call to call.
#[derive(Debug, Default)]
pub struct MlpWork {
    rows: usize,
    /// Input of each layer (the first is the MLP's input).
    acts: Vec<Vec<f32>>,
    /// Pre-activation of each hidden layer.
    pre: Vec<Vec<f32>>,
    pub out: Vec<f32>,
    d: Vec<f32>,
    d2: Vec<f32>,
}

impl MlpLayout {
    /// Layers `dims[0] → dims[1] → …` starting at offset `at` (advanced past them).
    pub fn new(dims: &[usize], mish: bool, at: &mut usize, sizes: &mut Vec<usize>) -> Self {
        let layers = dims
            .windows(2)
            .map(|d| {
                let w = *at;
                let b = w + d[0] * d[1];
                *at = b + d[1];
                sizes.extend([d[0] * d[1], d[1]]);
                Lin { w, b, i: d[0], o: d[1] }
            })
            .collect();
        Self { layers, mish }
    }

    pub fn input(&self) -> usize {
        self.layers.first().map_or(0, |l| l.i)
    }

    pub fn output(&self) -> usize {
        self.layers.last().map_or(0, |l| l.o)
    }

    pub fn forward(&self, p: &[f32], w: &mut MlpWork, x: &[f32], rows: usize, threads: usize) {
        let n = self.layers.len();
        w.rows = rows;
        w.acts.resize_with(n, Vec::new);
        w.pre.resize_with(n, Vec::new);
        w.acts[0].clear();
        w.acts[0].extend_from_slice(&x[..rows * self.input()]);
        for (i, l) in self.layers.iter().enumerate() {
            if i + 1 == n {
                dense(p, *l, &w.acts[i], rows, &mut w.out, threads);
            } else {
                let (a, rest) = w.acts.split_at_mut(i + 1);
                dense(p, *l, &a[i], rows, &mut w.pre[i], threads);
                let next = &mut rest[0];
                next.clear();
                next.extend_from_slice(&w.pre[i]);
                if self.mish {
                    mish(next);
                } else {
                    for v in next.iter_mut() {
                        *v = v.max(0.0);
                    }
                }
            }
        }
    }

    /// Forward without keeping activations (target and frozen evaluations): the result in
    /// `w.out`; a following `backward` is not allowed.
    pub fn infer(&self, p: &[f32], w: &mut MlpWork, x: &[f32], rows: usize, threads: usize) {
        let n = self.layers.len();
        let (mut cur, mut next) = (std::mem::take(&mut w.d), std::mem::take(&mut w.d2));
        for (i, l) in self.layers.iter().enumerate() {
            let src: &[f32] = if i == 0 { x } else { &cur };
            if i + 1 == n {
                dense(p, *l, src, rows, &mut w.out, threads);
                break;
            }
            dense(p, *l, src, rows, &mut next, threads);
            if self.mish {
                mish(&mut next);
            } else {
                next.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            std::mem::swap(&mut cur, &mut next);
        }
        (w.d, w.d2) = (cur, next);
        w.rows = 0;
    }

    /// Gradients of the last forward given `dout` [rows × output]: accumulated into `g`, and
    /// the input's gradient written to `dx` when given.
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        w: &mut MlpWork,
        dout: &[f32],
        dx: Option<&mut Vec<f32>>,
        threads: usize,
    ) {
        let rows = w.rows;
        let n = self.layers.len();
        w.d.clear();
        w.d.extend_from_slice(&dout[..rows * self.output()]);
        let mut dx = dx;
        for i in (0..n).rev() {
            let l = self.layers[i];
            if i == 0 {
                dense_back(p, g, l, &w.acts[0], &w.d, rows, dx.take(), threads);
                break;
            }
            dense_back(p, g, l, &w.acts[i], &w.d, rows, Some(&mut w.d2), threads);
            if self.mish {
                mish_grad(&mut w.d2, &w.pre[i - 1]);
            } else {
                for (d, x) in w.d2.iter_mut().zip(&w.pre[i - 1]) {
                    if *x <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
            std::mem::swap(&mut w.d, &mut w.d2);
        }
    }
}
