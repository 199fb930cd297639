//! State encoders, frozen (see `nn/encoder.rs`): one observation row → z on the unit sphere.

use super::kernels::{layer_norm, unit_rows};
use super::{Dense, FrozenMlp, Scratch};

#[derive(Debug, Clone)]
pub struct FrozenAttention {
    pub tokens: usize,
    pub width: usize,
    pub heads: usize,
    /// Fixed Fourier frequencies [D × E/2].
    pub fourier: Vec<f32>,
    /// Positional embedding [D × E].
    pub position: Vec<f32>,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub q: Dense,
    pub k: Dense,
    pub v: Dense,
    pub o: Dense,
    pub ln_eps: f32,
}

#[derive(Debug, Clone)]
pub struct FrozenEncoder {
    pub atn: Option<FrozenAttention>,
    pub mlp: FrozenMlp,
}

impl FrozenEncoder {
    pub fn z_dim(&self) -> usize {
        self.mlp.output()
    }

    /// z(s) for one observation, written to `z`; uses `scratch.bufs[0..4]`.
    pub fn encode(&self, s: &[f32], z: &mut Vec<f32>, scratch: &mut Scratch) {
        let [a, b, c, d, ..] = &mut scratch.bufs;
        match &self.atn {
            None => self.mlp.forward(s, 1, z, a),
            Some(atn) => {
                atn.forward(s, a, [b, c, d]);
                self.mlp.forward(a, 1, z, b);
            }
        }
        let width = z.len();
        unit_rows(z, width, None);
    }
}

impl FrozenAttention {
    /// Y = X + O(MHA(LN(X))) over the D dimension tokens, flattened to `out` [D·E].
    fn forward(&self, s: &[f32], out: &mut Vec<f32>, [n, qkv, y]: [&mut Vec<f32>; 3]) {
        let (d, e, half) = (self.tokens, self.width, self.width / 2);
        let two_pi = 2.0 * std::f32::consts::PI;
        out.resize(d * e, 0.0);
        for i in 0..d {
            for k in 0..half {
                let f = s[i] * self.fourier[i * half + k] * two_pi;
                out[i * e + k] = f.sin() + self.position[i * e + k];
                out[i * e + half + k] = f.cos() + self.position[i * e + half + k];
            }
        }
        n.resize(d * e, 0.0);
        layer_norm(n, out, &self.gamma, &self.beta, self.ln_eps);
        // q, k, v side by side in one buffer: [3 × D × E].
        qkv.resize(3 * d * e, 0.0);
        let mut part = Vec::new();
        for (slot, lin) in [&self.q, &self.k, &self.v].into_iter().enumerate() {
            lin.forward(n, d, &mut part);
            qkv[slot * d * e..(slot + 1) * d * e].copy_from_slice(&part);
        }
        let (q, rest) = qkv.split_at(d * e);
        let (kk, v) = rest.split_at(d * e);
        let dh = e / self.heads;
        let scale = 1.0 / (dh as f32).sqrt();
        y.clear();
        y.resize(d * e, 0.0);
        let mut att = vec![0.0f32; d];
        for h in 0..self.heads {
            let col = h * dh;
            for i in 0..d {
                let qi = &q[i * e + col..i * e + col + dh];
                for (j, a) in att.iter_mut().enumerate() {
                    let kj = &kk[j * e + col..j * e + col + dh];
                    *a = qi.iter().zip(kj).map(|(x, w)| x * w).sum::<f32>() * scale;
                }
                let m = att.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0;
                for a in att.iter_mut() {
                    *a = (*a - m).exp();
                    sum += *a;
                }
                for (j, a) in att.iter().enumerate() {
                    let w = a / sum;
                    for c in 0..dh {
                        y[i * e + col + c] += w * v[j * e + col + c];
                    }
                }
            }
        }
        self.o.forward(y, d, &mut part);
        for (o, p) in out.iter_mut().zip(&part) {
            *o += p;
        }
    }
}
