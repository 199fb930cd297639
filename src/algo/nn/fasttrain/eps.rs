//! The LayerNorm residual ε-network (`nn::resnet::EpsNet`) over a flat parameter vector:
//! forward with the activations the backward pass needs, and the backward pass itself. The flat
//! layout is burn's visit order of `EpsNet` (checked against the module at construction).

use crate::algo::nn::LN_EPS;
use crate::algo::nn::frozen::kernels::{
    add_col_sums, broadcast_rows, layer_norm_backward, layer_norm_train, matmul_t, mish_grad, mish_into,
};
use crate::algo::nn::resnet::{EpsNet, EpsNetShape};

/// Offsets of one dense layer's weight [i × o] and bias [o] in the flat vector.
#[derive(Debug, Clone, Copy)]
pub(super) struct Lin {
    pub w: usize,
    pub b: usize,
    pub i: usize,
    pub o: usize,
}

#[derive(Debug, Clone, Copy)]
struct BlockAt {
    gamma: usize,
    beta: usize,
    up: Lin,
    down: Lin,
}

/// Where every parameter of an `EpsNet` of a given shape sits in the flat vector.
#[derive(Debug, Clone)]
pub struct EpsLayout {
    pub act: usize,
    pub cond_in: usize,
    pub hidden: usize,
    half: usize,
    time: usize,
    cond1: Lin,
    cond2: Lin,
    input: Lin,
    blocks: Vec<BlockAt>,
    out: Lin,
    pub total: usize,
    sizes: Vec<usize>,
}

impl EpsLayout {
    pub fn new(act: usize, cond_in: usize, s: &EpsNetShape) -> Self {
        let mut at = 0usize;
        let mut sizes = Vec::new();
        let mut take = |n: usize| {
            let o = at;
            at += n;
            sizes.push(n);
            o
        };
        let half = s.time_dim / 2;
        let time = take(half);
        let lin = |i: usize, o: usize, take: &mut dyn FnMut(usize) -> usize| Lin {
            w: take(i * o),
            b: take(o),
            i,
            o,
        };
        let cond1 = lin(s.time_dim, s.cond_dim, &mut take);
        let cond2 = lin(s.cond_dim, s.cond_dim, &mut take);
        let input = lin(act + cond_in + s.cond_dim, s.hidden, &mut take);
        let h = s.hidden;
        let blocks = (0..s.blocks)
            .map(|_| BlockAt {
                gamma: take(h),
                beta: take(h),
                up: lin(h, 4 * h, &mut take),
                down: lin(4 * h, h, &mut take),
            })
            .collect();
        let out = lin(h, act, &mut take);
        Self {
            act,
            cond_in,
            hidden: h,
            half,
            time,
            cond1,
            cond2,
            input,
            blocks,
            out,
            total: at,
            sizes,
        }
    }

    /// Errors unless `sizes` (from `flat::flatten` of an `EpsNet`) is this layout's order.
    pub fn check(&self, sizes: &[usize]) -> Result<(), super::LayoutError> {
        if sizes == self.sizes {
            Ok(())
        } else {
            Err(super::LayoutError::Layout {
                what: "EpsNet",
                got: sizes.to_vec(),
                expected: self.sizes.clone(),
            })
        }
    }

    /// The layout of `net` (whose shape the caller knows), verified against the module.
    pub fn of(
        net: &EpsNet,
        act: usize,
        cond_in: usize,
        s: &EpsNetShape,
    ) -> Result<(Self, Vec<f32>), super::LayoutError> {
        let l = Self::new(act, cond_in, s);
        let (flat, sizes) = super::flat::flatten(net);
        l.check(&sizes)?;
        Ok((l, flat))
    }
}

/// Activations kept for the backward pass, and gradient scratch; reused from step to step.
#[derive(Debug, Default)]
pub struct EpsWork {
    rows: usize,
    t: Vec<f32>,
    tf: Vec<f32>,
    c1: Vec<f32>,
    m1: Vec<f32>,
    x0: Vec<f32>,
    /// Residual stream entering each block, and after the last one.
    h: Vec<Vec<f32>>,
    masks: Vec<Vec<f32>>,
    xhat: Vec<Vec<f32>>,
    inv: Vec<Vec<f32>>,
    ln: Vec<Vec<f32>>,
    u: Vec<Vec<f32>>,
    mu: Vec<Vec<f32>>,
    mo: Vec<f32>,
    pub out: Vec<f32>,
    d_out: Vec<f32>,
    dh: Vec<f32>,
    d_big: Vec<f32>,
    d_mid: Vec<f32>,
    d_cond: Vec<f32>,
    d_small: Vec<f32>,
}

pub(super) fn sized(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    v.resize(n, 0.0);
    &mut v[..n]
}

/// y = x·W + b for `rows` rows.
pub(super) fn dense(p: &[f32], l: Lin, x: &[f32], rows: usize, y: &mut Vec<f32>, threads: usize) {
    let y = sized(y, rows * l.o);
    broadcast_rows(y, &p[l.b..l.b + l.o]);
    matmul_t(
        y,
        x,
        false,
        &p[l.w..l.w + l.i * l.o],
        false,
        (rows, l.i, l.o),
        true,
        threads,
    );
}

/// dW += xᵀ·dy, db += Σ dy; and, when `dx` is given, dx = dy·Wᵀ.
#[allow(clippy::too_many_arguments)]
pub(super) fn dense_back(
    p: &[f32],
    g: &mut [f32],
    l: Lin,
    x: &[f32],
    dy: &[f32],
    rows: usize,
    dx: Option<&mut Vec<f32>>,
    threads: usize,
) {
    matmul_t(
        &mut g[l.w..l.w + l.i * l.o],
        x,
        true,
        dy,
        false,
        (l.i, rows, l.o),
        true,
        threads,
    );
    add_col_sums(&mut g[l.b..l.b + l.o], dy);
    if let Some(dx) = dx {
        let dx = sized(dx, rows * l.i);
        matmul_t(
            dx,
            dy,
            false,
            &p[l.w..l.w + l.i * l.o],
            true,
            (rows, l.o, l.i),
            false,
            threads,
        );
    }
}

impl EpsLayout {
    /// ε(a_t, cond, t) for `rows` rows into `w.out`, keeping the activations for
    /// [`EpsLayout::backward`]. `masks`: one inverted-dropout mask [rows × hidden] per block.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        p: &[f32],
        w: &mut EpsWork,
        a_t: &[f32],
        cond: &[f32],
        t: &[f32],
        masks: Option<&[Vec<f32>]>,
        rows: usize,
        threads: usize,
    ) {
        let (half, h) = (self.half, self.hidden);
        w.rows = rows;
        w.t.clear();
        w.t.extend_from_slice(&t[..rows]);
        // Learnable Fourier features: f = 2π·t·W, [cos f, sin f].
        let tf = sized(&mut w.tf, rows * 2 * half);
        let fw = &p[self.time..self.time + half];
        for (r, row) in tf.chunks_exact_mut(2 * half).enumerate() {
            for j in 0..half {
                let f = t[r] * fw[j] * (2.0 * std::f32::consts::PI);
                row[j] = f.cos();
                row[half + j] = f.sin();
            }
        }
        dense(p, self.cond1, &w.tf, rows, &mut w.c1, threads);
        mish_into(sized(&mut w.m1, w.c1.len()), &w.c1);
        let (a, ci, cd) = (self.act, self.cond_in, self.cond2.o);
        // x0 = [a_t, cond_in, time conditioning]; the time part is written by the cond2 layer.
        let width = a + ci + cd;
        let mut tc = std::mem::take(&mut w.d_small);
        dense(p, self.cond2, &w.m1, rows, &mut tc, threads);
        let x0 = sized(&mut w.x0, rows * width);
        for r in 0..rows {
            let row = &mut x0[r * width..(r + 1) * width];
            row[..a].copy_from_slice(&a_t[r * a..(r + 1) * a]);
            row[a..a + ci].copy_from_slice(&cond[r * ci..(r + 1) * ci]);
            row[a + ci..].copy_from_slice(&tc[r * cd..(r + 1) * cd]);
        }
        w.d_small = tc;
        let nb = self.blocks.len();
        for v in [
            &mut w.h,
            &mut w.xhat,
            &mut w.inv,
            &mut w.ln,
            &mut w.u,
            &mut w.mu,
            &mut w.masks,
        ] {
            v.resize_with(nb + 1, Vec::new);
        }
        dense(p, self.input, &w.x0, rows, &mut w.h[0], threads);
        for (i, b) in self.blocks.iter().enumerate() {
            let (cur, rest) = w.h.split_at_mut(i + 1);
            let x = &cur[i];
            let src: &[f32] = match masks {
                Some(m) => {
                    let xm = sized(&mut w.masks[i], rows * h);
                    for ((o, v), k) in xm.iter_mut().zip(x).zip(&m[i]) {
                        *o = v * k;
                    }
                    &w.masks[i]
                }
                None => x,
            };
            sized(&mut w.xhat[i], rows * h);
            sized(&mut w.inv[i], rows);
            sized(&mut w.ln[i], rows * h);
            layer_norm_train(
                &mut w.ln[i],
                &mut w.xhat[i],
                &mut w.inv[i],
                src,
                &p[b.gamma..b.gamma + h],
                &p[b.beta..b.beta + h],
                LN_EPS as f32,
            );
            dense(p, b.up, &w.ln[i], rows, &mut w.u[i], threads);
            mish_into(sized(&mut w.mu[i], w.u[i].len()), &w.u[i]);
            let next = &mut rest[0];
            dense(p, b.down, &w.mu[i], rows, next, threads);
            for (n, r) in next.iter_mut().zip(x) {
                *n += r;
            }
        }
        mish_into(sized(&mut w.mo, w.h[nb].len()), &w.h[nb]);
        dense(p, self.out, &w.mo, rows, &mut w.out, threads);
    }

    /// Weighted ε-regression loss mean_b w_b·Σ_a (ε_b − target_b)² of the last forward and its
    /// gradient, accumulated into `g` (the caller zeroes it). `weights` None = all ones.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_backward(
        &self,
        p: &[f32],
        w: &mut EpsWork,
        target: &[f32],
        weights: Option<&[f32]>,
        masks: Option<&[Vec<f32>]>,
        g: &mut [f32],
        threads: usize,
    ) -> f64 {
        let (rows, a) = (w.rows, self.act);
        let d_out = sized(&mut w.d_out, rows * a);
        let mut loss = 0.0f64;
        for r in 0..rows {
            let wr = weights.map_or(1.0, |ws| ws[r]);
            let mut sq = 0.0f32;
            for k in 0..a {
                let e = w.out[r * a + k] - target[r * a + k];
                sq += e * e;
                d_out[r * a + k] = 2.0 * wr * e / rows as f32;
            }
            loss += f64::from(wr * sq);
        }
        self.backward(p, w, masks, g, threads);
        loss / rows as f64
    }

    fn backward(&self, p: &[f32], w: &mut EpsWork, masks: Option<&[Vec<f32>]>, g: &mut [f32], threads: usize) {
        let (rows, h, nb) = (w.rows, self.hidden, self.blocks.len());
        let mut dh = std::mem::take(&mut w.dh);
        dense_back(p, g, self.out, &w.mo, &w.d_out, rows, Some(&mut dh), threads);
        mish_grad(&mut dh, &w.h[nb]);
        for (i, b) in self.blocks.iter().enumerate().rev() {
            // dh: gradient w.r.t. the stream leaving block i.
            dense_back(p, g, b.down, &w.mu[i], &dh, rows, Some(&mut w.d_big), threads);
            mish_grad(&mut w.d_big, &w.u[i]);
            dense_back(p, g, b.up, &w.ln[i], &w.d_big, rows, Some(&mut w.d_mid), threads);
            let mut dx = std::mem::take(&mut w.d_cond);
            sized(&mut dx, rows * h);
            let (gg, gb) = g.split_at_mut(b.beta);
            layer_norm_backward(
                &mut dx,
                &mut gg[b.gamma..b.gamma + h],
                &mut gb[..h],
                &w.d_mid,
                &w.xhat[i],
                &w.inv[i],
                &p[b.gamma..b.gamma + h],
            );
            match masks {
                Some(m) => {
                    for ((d, x), k) in dh.iter_mut().zip(&dx).zip(&m[i]) {
                        *d += x * k;
                    }
                }
                None => {
                    for (d, x) in dh.iter_mut().zip(&dx) {
                        *d += x;
                    }
                }
            }
            w.d_cond = dx;
        }
        // Input layer: weights, and the gradient of its time-conditioning columns only (the
        // action and conditioning inputs are data).
        let inp = self.input;
        matmul_t(
            &mut g[inp.w..inp.w + inp.i * inp.o],
            &w.x0,
            true,
            &dh,
            false,
            (inp.i, rows, inp.o),
            true,
            threads,
        );
        add_col_sums(&mut g[inp.b..inp.b + inp.o], &dh);
        let (a, ci, cd) = (self.act, self.cond_in, self.cond2.o);
        let tw = inp.w + (a + ci) * inp.o;
        let d_cond = sized(&mut w.d_cond, rows * cd);
        matmul_t(
            d_cond,
            &dh,
            false,
            &p[tw..tw + cd * inp.o],
            true,
            (rows, inp.o, cd),
            false,
            threads,
        );
        w.dh = dh;
        dense_back(p, g, self.cond2, &w.m1, &w.d_cond, rows, Some(&mut w.d_small), threads);
        mish_grad(&mut w.d_small, &w.c1);
        dense_back(p, g, self.cond1, &w.tf, &w.d_small, rows, Some(&mut w.d_mid), threads);
        // Fourier features: d f = −d cos·sin f + d sin·cos f; dW_j = Σ_b d f_bj · 2π t_b.
        let half = self.half;
        let gt = &mut g[self.time..self.time + half];
        for r in 0..rows {
            let (tf, dtf) = (&w.tf[r * 2 * half..], &w.d_mid[r * 2 * half..]);
            let scale = w.t[r] * (2.0 * std::f32::consts::PI);
            for j in 0..half {
                let df = -dtf[j] * tf[half + j] + dtf[half + j] * tf[j];
                gt[j] += df * scale;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::algo::nn::fasttrain::testing::{grads_of, rel_err};
    use burn::module::Module;
    use burn::tensor::Device;

    use super::*;
    use crate::algo::nn::{dropout_mask, host, normal, tensor2};
    use crate::rng::rng;

    /// The hand-written forward and backward against burn autodiff on the same parameters.
    #[test]
    fn forward_and_gradients_match_burn_autodiff() {
        let dev = Device::flex().autodiff();
        let shape = EpsNetShape {
            hidden: 16,
            blocks: 2,
            time_dim: 8,
            cond_dim: 12,
            dropout: 0.1,
        };
        let (act, ci, rows) = (3, 5, 37);
        let mut g = rng(7);
        let net = EpsNet::new(act, ci, &shape, &mut g, &dev);
        let (layout, p) = EpsLayout::of(&net, act, ci, &shape).unwrap();
        assert_eq!(p.len(), net.num_params());
        for with_masks in [false, true] {
            let noisy = normal(rows * act, &mut g);
            let cond = normal(rows * ci, &mut g);
            let t: Vec<f32> = (0..rows).map(|i| (i % 5) as f32 * 0.7 + 0.05).collect();
            let target = normal(rows * act, &mut g);
            let weights: Vec<f32> = (0..rows).map(|i| 0.1 + (i % 4) as f32).collect();
            let masks: Option<Vec<Vec<f32>>> = with_masks.then(|| {
                (0..shape.blocks)
                    .map(|_| dropout_mask(rows * 16, 0.1, &mut g))
                    .collect()
            });
            let mut w = EpsWork::default();
            let mut grad = vec![0.0f32; p.len()];
            layout.forward(&p, &mut w, &noisy, &cond, &t, masks.as_deref(), rows, 1);
            let out = w.out.clone();
            let loss = layout.loss_backward(&p, &mut w, &target, Some(&weights), masks.as_deref(), &mut grad, 1);

            let tm = masks
                .clone()
                .map(|ms| ms.into_iter().map(|m| tensor2(m, [rows, 16], &dev)).collect());
            let eps = net.forward(
                tensor2(noisy.clone(), [rows, act], &dev),
                tensor2(cond.clone(), [rows, ci], &dev),
                tensor2(t.clone(), [rows, 1], &dev),
                &tm,
            );
            assert!(rel_err(&out, &host(eps.clone())) < 1e-5, "forward");
            let err = (eps - tensor2(target.clone(), [rows, act], &dev))
                .powi_scalar(2)
                .sum_dim(1);
            let bl = (err * tensor2(weights.clone(), [rows, 1], &dev)).mean();
            let burn_loss = f64::from(bl.clone().into_scalar::<f32>());
            assert!(
                (loss - burn_loss).abs() < 1e-5 * burn_loss.abs().max(1.0),
                "{loss} vs {burn_loss}"
            );
            let grads = bl.backward();
            let burn_grad = grads_of(&net, &grads);
            assert_eq!(burn_grad.len(), grad.len());
            // Per parameter tensor, so a wrong small block (the time features) cannot hide
            // behind a large one.
            let mut at = 0;
            for n in &layout.sizes {
                let (ours, theirs) = (&grad[at..at + n], &burn_grad[at..at + n]);
                assert!(
                    rel_err(ours, theirs) < 1e-4,
                    "masks {with_masks}: parameter at {at} (len {n}): rel err {}",
                    rel_err(ours, theirs)
                );
                assert!(theirs.iter().any(|x| *x != 0.0), "parameter at {at} has no gradient");
                at += n;
            }
        }
    }
}
