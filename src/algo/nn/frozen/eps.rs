//! FISOR's LayerNorm residual ε-network, frozen (see `resnet.rs` for the architecture).

use super::kernels::{add_rows, broadcast_rows, layer_norm, matmul, mish};
use super::{Dense, Scratch};

#[derive(Debug, Clone)]
pub struct FrozenBlock {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub up: Dense,
    pub down: Dense,
}

/// The input layer acts on `[a_t, s, cond(t)]`; its rows for `a_t` and `s` are kept, the
/// `cond(t)` part is folded into one bias per sampler step.
#[derive(Debug, Clone)]
pub struct FrozenEps {
    pub act_dim: usize,
    pub state_dim: usize,
    pub hidden: usize,
    /// Input-layer rows for `a_t` then `s`: [(A + S) × H].
    pub w_in: Vec<f32>,
    /// Per sampler step j: cond(j)·W_cond + b_in, [H].
    pub step_bias: Vec<Vec<f32>>,
    pub blocks: Vec<FrozenBlock>,
    pub out: Dense,
    pub ln_eps: f32,
}

impl FrozenEps {
    /// Number of weights (what one ε evaluation streams through).
    pub fn weights(&self) -> usize {
        self.w_in.len()
            + self.step_bias.first().map_or(0, Vec::len)
            + self.blocks.iter().map(|b| b.up.w.len() + b.down.w.len()).sum::<usize>()
            + self.out.w.len()
    }

    /// s·W_s for the conditioning row `s` shared by all candidates, [H].
    pub fn project_state(&self, s: &[f32], out: &mut Vec<f32>) {
        let (a, h) = (self.act_dim, self.hidden);
        out.resize(h, 0.0);
        matmul(
            out,
            s,
            &self.w_in[a * h..(a + self.state_dim) * h],
            1,
            self.state_dim,
            h,
            false,
        );
    }

    /// ε for `rows` noisy actions `x_t` [rows × A] at step `j`, conditioned on the projected
    /// state `s_proj` (from [`Self::project_state`]). The result is in `scratch.bufs[0]`;
    /// bufs 0–3 are used.
    pub fn forward(&self, x_t: &[f32], s_proj: &[f32], j: usize, rows: usize, scratch: &mut Scratch) {
        let (a, h) = (self.act_dim, self.hidden);
        let [eps, hb, nb, ub, ..] = &mut scratch.bufs;
        hb.resize(rows * h, 0.0);
        broadcast_rows(hb, s_proj);
        add_rows(hb, &self.step_bias[j]);
        matmul(hb, x_t, &self.w_in[..a * h], rows, a, h, true);
        nb.resize(rows * h, 0.0);
        for b in &self.blocks {
            layer_norm(nb, hb, &b.gamma, &b.beta, self.ln_eps);
            b.up.forward(nb, rows, ub);
            mish(ub);
            // x = r + (u·W_down + b_down), accumulated in place.
            add_rows(hb, &b.down.b);
            matmul(hb, ub, &b.down.w, rows, b.down.input, h, true);
        }
        nb.copy_from_slice(hb);
        mish(nb);
        self.out.forward(nb, rows, eps);
    }
}
