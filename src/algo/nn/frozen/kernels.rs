//! Host f32 kernels of the inference fast path: GEMM (the `gemm` crate, which dispatches to
//! AVX2/AVX-512 micro-kernels at run time), and Mish / LayerNorm / exp written as plain loops
//! that the compiler vectorizes inside `#[target_feature]` wrappers chosen at run time (the
//! default x86-64 target has neither AVX nor FMA).

/// `out[rows×n] (+)= x[rows×k] · w[k×n]`, all row-major; `accumulate` adds to `out`.
pub fn matmul(out: &mut [f32], x: &[f32], w: &[f32], rows: usize, k: usize, n: usize, accumulate: bool) {
    assert!(
        out.len() >= rows * n && x.len() >= rows * k && w.len() >= k * n,
        "matmul shapes: out {} x {} w {} for {rows}×{k}·{k}×{n}",
        out.len(),
        x.len(),
        w.len()
    );
    if rows == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out[..rows * n].fill(0.0);
        }
        return;
    }
    // SAFETY: the assertion above guarantees every index the strides reach is in bounds.
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `out[m×n] (+)= op(a)·op(b)` with op(a) [m×k] and op(b) [k×n]; `a` is stored row-major as
/// [m×k] (or [k×m] when `ta`), `b` as [k×n] (or [n×k] when `tb`): transposes are strides, never
/// copies. `threads` > 1 splits the output blocks of large products (≥ 2^24 multiply-adds;
/// below that, measured here, waking the pool costs more than it saves) over the global rayon
/// pool; the reduction order of each element is unchanged, so results do not depend on it.
#[allow(clippy::too_many_arguments)]
pub fn matmul_t(
    out: &mut [f32],
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    (m, k, n): (usize, usize, usize),
    accumulate: bool,
    threads: usize,
) {
    assert!(
        out.len() >= m * n && a.len() >= m * k && b.len() >= k * n,
        "matmul_t shapes: out {} a {} b {} for {m}×{k}·{k}×{n}",
        out.len(),
        a.len(),
        b.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out[..m * n].fill(0.0);
        }
        return;
    }
    let (a_cs, a_rs) = if ta { (m as isize, 1) } else { (1, k as isize) };
    let (b_cs, b_rs) = if tb { (k as isize, 1) } else { (1, n as isize) };
    let par = if threads > 1 && m * n * k >= 1 << 24 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the assertion above bounds every index the strides reach.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Runs `$body` compiled for AVX2+FMA when the CPU has them, else for the baseline target.
macro_rules! dispatch {
    ($name:ident, $generic:ident, ($($arg:ident: $ty:ty),*)) => {
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn fast($($arg: $ty),*) {
                    $generic($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the features `fast` is compiled for were just detected.
                    return unsafe { fast($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}

dispatch!(mish_serial, mish_generic, (xs: &mut [f32]));
dispatch!(mish_into_serial, mish_into_generic, (out: &mut [f32], x: &[f32]));
dispatch!(layer_norm, layer_norm_generic, (out: &mut [f32], x: &[f32], gamma: &[f32], beta: &[f32], eps: f32));
dispatch!(add_rows, add_rows_generic, (out: &mut [f32], row: &[f32]));

/// Element-wise kernels split over the rayon pool from this many elements (paper-size
/// training: a 1024 × 1024 activation); below it one thread is faster than waking the pool.
/// Results do not depend on the split (each element is computed alone).
const PAR_ELEMENTS: usize = 1 << 17;

/// Mish in place.
pub fn mish(xs: &mut [f32]) {
    use rayon::prelude::*;
    if xs.len() < PAR_ELEMENTS || rayon::current_num_threads() < 2 {
        return mish_serial(xs);
    }
    let chunk = xs.len().div_ceil(rayon::current_num_threads());
    xs.par_chunks_mut(chunk).for_each(mish_serial);
}

/// `out ← Mish(x)` (bitwise what [`mish`] computes in place; saves the copy when the input
/// must be kept for the backward pass).
pub fn mish_into(out: &mut [f32], x: &[f32]) {
    assert_eq!(out.len(), x.len(), "mish_into lengths");
    split_pairs(out, x, mish_into_serial);
}

/// `g ← g · Mish′(x)` (see `mish_grad_generic`).
pub fn mish_grad(g: &mut [f32], x: &[f32]) {
    split_pairs(g, x, mish_grad_serial);
}

/// `f(out, x)` over matching chunks, split over the rayon pool above [`PAR_ELEMENTS`].
fn split_pairs(out: &mut [f32], x: &[f32], f: fn(&mut [f32], &[f32])) {
    use rayon::prelude::*;
    if out.len() < PAR_ELEMENTS || rayon::current_num_threads() < 2 {
        return f(out, x);
    }
    let chunk = out.len().div_ceil(rayon::current_num_threads());
    out.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(o, x)| f(o, x));
}

/// e^x for f32 without libm calls (Cephes `expf`: round-to-nearest range reduction by ln 2,
/// degree-5 polynomial; ≈1 ulp), branch-free so loops over it vectorize.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5·2^23: adding it rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + MAGIC;
    let n = shifted - MAGIC;
    let ni = shifted.to_bits() as i32 - MAGIC.to_bits() as i32;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(((ni + 127) << 23) as u32)
}

/// Mish(x) = x·tanh(softplus(x)) = x·n/(n + 2) with n = eˣ(eˣ + 2): one exponential.
#[inline(always)]
pub fn mish1(x: f32) -> f32 {
    let e = exp(x.min(20.0));
    let n = e * (e + 2.0);
    x * n / (n + 2.0)
}

#[inline(always)]
fn mish_generic(xs: &mut [f32]) {
    for v in xs {
        *v = mish1(*v);
    }
}

#[inline(always)]
fn mish_into_generic(out: &mut [f32], x: &[f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o = mish1(*v);
    }
}

/// Row-wise LayerNorm over the width of `gamma` (biased variance, as burn computes it).
#[inline(always)]
fn layer_norm_generic(out: &mut [f32], x: &[f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let w = gamma.len();
    for (o, xr) in out.chunks_exact_mut(w).zip(x.chunks_exact(w)) {
        let mean = xr.iter().sum::<f32>() / w as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / w as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for k in 0..w {
            o[k] = (xr[k] - mean) * inv * gamma[k] + beta[k];
        }
    }
}

dispatch!(mish_grad_serial, mish_grad_generic, (g: &mut [f32], x: &[f32]));
dispatch!(
    layer_norm_train,
    layer_norm_train_generic,
    (out: &mut [f32], xhat: &mut [f32], inv: &mut [f32], x: &[f32], gamma: &[f32], beta: &[f32], eps: f32)
);

/// `g ← g · Mish′(x)` (training): Mish′ = tanh(sp) + x·σ(x)·(1 − tanh²(sp)), sp = softplus(x),
/// with tanh(sp) = n/(n + 2), n = eˣ(eˣ + 2).
#[inline(always)]
fn mish_grad_generic(g: &mut [f32], x: &[f32]) {
    for (g, &x) in g.iter_mut().zip(x) {
        let e = exp(x.min(20.0));
        let n = e * (e + 2.0);
        let th = n / (n + 2.0);
        let sig = e / (1.0 + e);
        *g *= th + x * sig * (1.0 - th * th);
    }
}

/// LayerNorm that also keeps what the backward pass needs: the normalized rows `xhat` and each
/// row's 1/σ in `inv`.
#[inline(always)]
fn layer_norm_train_generic(
    out: &mut [f32],
    xhat: &mut [f32],
    inv: &mut [f32],
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    let w = gamma.len();
    for (((o, xh), xr), iv) in out
        .chunks_exact_mut(w)
        .zip(xhat.chunks_exact_mut(w))
        .zip(x.chunks_exact(w))
        .zip(inv.iter_mut())
    {
        let mean = xr.iter().sum::<f32>() / w as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / w as f32;
        let r = 1.0 / (var + eps).sqrt();
        *iv = r;
        for k in 0..w {
            xh[k] = (xr[k] - mean) * r;
            o[k] = xh[k] * gamma[k] + beta[k];
        }
    }
}

/// LayerNorm backward: `dx` (overwritten) from `dy`, the kept `xhat` / `inv`; accumulates
/// `dgamma` and `dbeta`.
pub fn layer_norm_backward(
    dx: &mut [f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
    dy: &[f32],
    xhat: &[f32],
    inv: &[f32],
    gamma: &[f32],
) {
    let w = gamma.len();
    let wf = w as f32;
    for (((dxr, dyr), xh), &iv) in dx
        .chunks_exact_mut(w)
        .zip(dy.chunks_exact(w))
        .zip(xhat.chunks_exact(w))
        .zip(inv)
    {
        let (mut s1, mut s2) = (0.0f32, 0.0f32);
        for k in 0..w {
            let d = dyr[k] * gamma[k];
            dgamma[k] += dyr[k] * xh[k];
            dbeta[k] += dyr[k];
            s1 += d;
            s2 += d * xh[k];
        }
        let (m1, m2) = (s1 / wf, s2 / wf);
        for k in 0..w {
            dxr[k] = iv * (dyr[k] * gamma[k] - m1 - xh[k] * m2);
        }
    }
}

/// Column sums of a row-major [rows × width] matrix, added to `out` (bias gradients).
pub fn add_col_sums(out: &mut [f32], x: &[f32]) {
    for row in x.chunks_exact(out.len()) {
        for (o, v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
}

/// Adds `row` to every row of `out`.
#[inline(always)]
fn add_rows_generic(out: &mut [f32], row: &[f32]) {
    for o in out.chunks_exact_mut(row.len()) {
        for (a, b) in o.iter_mut().zip(row) {
            *a += b;
        }
    }
}

/// Row-wise v / max(‖v‖₂, 1e-12) in place (the encoders' unit sphere); each row's norm is
/// pushed to `norms` (cleared first) when given, for a backward pass.
pub fn unit_rows(v: &mut [f32], width: usize, mut norms: Option<&mut Vec<f32>>) {
    if let Some(n) = norms.as_deref_mut() {
        n.clear();
    }
    for row in v.chunks_exact_mut(width) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|x| *x /= n);
        if let Some(ns) = norms.as_deref_mut() {
            ns.push(n);
        }
    }
}

/// `out` = rows [x_r, y_r] of two row-major matrices of widths `xw` and `yw`, side by side.
pub fn concat_rows(x: &[f32], xw: usize, y: &[f32], yw: usize, rows: usize, out: &mut Vec<f32>) {
    out.clear();
    out.reserve(rows * (xw + yw));
    for r in 0..rows {
        out.extend_from_slice(&x[r * xw..(r + 1) * xw]);
        out.extend_from_slice(&y[r * yw..(r + 1) * yw]);
    }
}

/// Fills every row of `out` with `row`.
pub fn broadcast_rows(out: &mut [f32], row: &[f32]) {
    for o in out.chunks_exact_mut(row.len()) {
        o.copy_from_slice(row);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_to_a_few_ulp() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let rel = ((f64::from(exp(x)) - f64::from(x).exp()) / f64::from(x).exp()).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp(-200.0), exp(-87.0));
    }

    #[test]
    fn mish_matches_its_definition() {
        let mut xs: Vec<f32> = (-400..400).map(|i| i as f32 * 0.07).collect();
        let reference: Vec<f64> = xs
            .iter()
            .map(|&x| {
                let x = f64::from(x);
                x * (1.0 + x.exp()).ln().tanh()
            })
            .collect();
        mish(&mut xs);
        for (got, want) in xs.iter().zip(&reference) {
            assert!(
                (f64::from(*got) - want).abs() <= 1e-6 * want.abs().max(1e-3),
                "{got} vs {want}"
            );
        }
    }

    #[test]
    fn split_mish_and_its_gradient_equal_the_serial_kernels_bitwise() {
        // Above the split threshold, on a pool of 2 (the CI machine's size) and uneven length.
        let n = PAR_ELEMENTS * 2 + 77;
        let x: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.001).sin() * 6.0).collect();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let (mut split, mut serial) = (x.clone(), x.clone());
        pool.install(|| mish(&mut split));
        mish_serial(&mut serial);
        assert_eq!(split, serial);
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let mut into = vec![f32::NAN; n];
            pool.install(|| mish_into(&mut into, &x));
            assert_eq!(into, serial, "mish_into on {threads} thread(s)");
        }
        let g0: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.003).cos()).collect();
        let (mut gs, mut gt) = (g0.clone(), g0);
        pool.install(|| mish_grad(&mut gs, &x));
        mish_grad_serial(&mut gt, &x);
        assert_eq!(gs, gt);
    }

    #[test]
    fn transposed_products_match_naive_loops_and_threads_change_nothing() {
        let (m, k, n) = (70, 90, 50);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let mut out = vec![0.0f32; m * n];
            matmul_t(&mut out, &a, ta, &b, tb, (m, k, n), false, 1);
            for r in 0..m {
                for c in 0..n {
                    let want: f32 = (0..k)
                        .map(|j| {
                            let x = if ta { a[j * m + r] } else { a[r * k + j] };
                            let y = if tb { b[c * k + j] } else { b[j * n + c] };
                            x * y
                        })
                        .sum();
                    assert!((out[r * n + c] - want).abs() < 1e-3, "{ta} {tb} {r} {c}");
                }
            }
        }
        // Large enough to be split: the split is over output blocks, so bitwise the same.
        let (m, k, n) = (256, 256, 512);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.013).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.007).cos()).collect();
        let (mut one, mut two) = (vec![0.0f32; m * n], vec![0.0f32; m * n]);
        matmul_t(&mut one, &a, true, &b, false, (m, k, n), false, 1);
        matmul_t(&mut two, &a, true, &b, false, (m, k, n), false, 2);
        assert_eq!(one, two);
    }

    #[test]
    fn matmul_and_layer_norm_against_naive_loops() {
        let (rows, k, n) = (3, 5, 7);
        let x: Vec<f32> = (0..rows * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let w: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut out = vec![1.0f32; rows * n];
        matmul(&mut out, &x, &w, rows, k, n, true);
        for r in 0..rows {
            for c in 0..n {
                let want: f32 = 1.0 + (0..k).map(|j| x[r * k + j] * w[j * n + c]).sum::<f32>();
                assert!((out[r * n + c] - want).abs() < 1e-5);
            }
        }
        let (g, b) = (vec![2.0f32; n], vec![0.5f32; n]);
        let mut ln = vec![0.0f32; rows * n];
        layer_norm(&mut ln, &out, &g, &b, 1e-6);
        for row in ln.chunks(n) {
            let mean: f32 = row.iter().map(|v| (v - 0.5) / 2.0).sum::<f32>() / n as f32;
            let var: f32 = row.iter().map(|v| ((v - 0.5) / 2.0).powi(2)).sum::<f32>() / n as f32;
            assert!(mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-3, "{mean} {var}");
        }
    }
}
