//! Phase 2's losses on burn (the reference engine, and the one the ATN encoder trains on):
//! L_reward = L_V + L_Q + δ·L_θ and L_cost = L_Vlow + L_Vup + L_Qh + δ·L_θh for one minibatch.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::contrastive::{contrastive_loss, neighbourhood, q_grid_input};
use super::fast_critics::Hyper;
use super::nets::{CostStack, RewardStack};
use crate::algo::iql::{expectile_loss, hj_target_tensor, safe_expectile_loss};
use crate::algo::nn::{host, tensor2};

/// One minibatch as tensors: `s`, `a`, `signal` (r or h), `mask` on the autodiff device; the
/// `_p` copies on the plain device (frozen and target forwards build no graph).
pub struct StackBatch<'a> {
    pub s: Tensor<2>,
    pub a: Tensor<2>,
    pub s_p: Tensor<2>,
    pub s2_p: Tensor<2>,
    pub a_p: Tensor<2>,
    pub signal: Tensor<2>,
    pub mask: Tensor<2>,
    /// Behaviour actions of the batch rows [rows × K × A].
    pub beh: &'a [f32],
    pub anchors: &'a [usize],
    /// ATN attention-dropout mask (None: off or MLP encoder).
    pub attn: Option<Tensor<4>>,
}

/// Brings a no-grad result from the plain device onto the autodiff device as a constant.
fn to_ad(t: Tensor<2>, dev: &Device) -> Tensor<2> {
    Tensor::from_data(t.into_data(), dev)
}

fn scalar(t: &Tensor<1>) -> f64 {
    f64::from(t.clone().into_scalar::<f32>())
}

/// Contrastive distances from the target network's Q aggregate on the grid.
fn neighbours(
    zbar: Tensor<2>,
    b: &StackBatch<'_>,
    hp: &Hyper,
    q_agg: impl Fn(Tensor<2>) -> Tensor<2>,
    plain: &Device,
) -> super::contrastive::Neighbourhood {
    let [_, zd] = zbar.dims();
    let ad = b.a_p.dims()[1];
    let (m, k) = (hp.subset, hp.k);
    let zbar_h = host(zbar.narrow(0, 0, m));
    let mut grid = Vec::new();
    q_grid_input(&zbar_h, b.beh, b.anchors, m, k, zd, ad, &mut grid);
    let qg = host(q_agg(tensor2(grid, [b.anchors.len() * k * m, zd + ad], plain)));
    neighbourhood(&qg, b.anchors, k, m)
}

/// The reward stack's loss and its parts (v, q, contrastive).
pub fn reward_loss(
    online: &RewardStack,
    target: &RewardStack,
    b: StackBatch<'_>,
    hp: &Hyper,
    dev: &Device,
    plain: &Device,
) -> (Tensor<1>, [f64; 3]) {
    let z = online.enc.forward(b.s.clone(), b.attn.clone());
    let frozen = online.valid();
    let v_next = to_ad(frozen.v.forward(frozen.enc.forward(b.s2_p.clone(), None)), dev);
    let zbar = target.enc.forward(b.s_p.clone(), None);
    let qbar = to_ad(target.q_agg(Tensor::cat(vec![zbar.clone(), b.a_p.clone()], 1)), dev);
    let l_v = expectile_loss(qbar - online.v.forward(z.clone()), hp.expectile);
    let y = (b.signal.clone() + b.mask.clone() * v_next * hp.gamma).detach();
    let za = Tensor::cat(vec![z.clone(), b.a.clone()], 1);
    let l_q = ((online.q[0].forward(za.clone()) - y.clone()).powi_scalar(2).mean()
        + (online.q[1].forward(za) - y).powi_scalar(2).mean())
        * 0.5;
    let nb = neighbours(zbar, &b, hp, |x| target.q_agg(x), plain);
    let l_c = contrastive_loss(z.narrow(0, 0, hp.subset), b.anchors, &nb, hp.eta, hp.nu, dev);
    let parts = [scalar(&l_v), scalar(&l_q), scalar(&l_c)];
    (l_v + l_q + l_c * hp.delta, parts)
}

/// The cost stack's loss and its parts (v_low, v_up, q_h, contrastive).
pub fn cost_loss(
    online: &CostStack,
    target: &CostStack,
    b: StackBatch<'_>,
    hp: &Hyper,
    dev: &Device,
    plain: &Device,
) -> (Tensor<1>, [f64; 4]) {
    let gamma = hp.gamma;
    let z = online.enc.forward(b.s.clone(), b.attn.clone());
    let frozen = online.valid();
    let v_next = to_ad(frozen.v_low.forward(frozen.enc.forward(b.s2_p.clone(), None)), dev);
    let zbar = target.enc.forward(b.s_p.clone(), None);
    let qbar = to_ad(
        target.q_target(Tensor::cat(vec![zbar.clone(), b.a_p.clone()], 1), hp.cost_ensemble),
        dev,
    );
    let l_low = safe_expectile_loss(qbar.clone() - online.v_low.forward(z.clone()), hp.expectile);
    let l_up = expectile_loss(qbar - online.v_up.forward(z.clone()), hp.expectile);
    let h = b.signal.clone();
    let y_h = hj_target_tensor(h, v_next, b.mask.clone(), gamma).detach();
    let za = Tensor::cat(vec![z.clone(), b.a.clone()], 1);
    let l_qh = ((online.q[0].forward(za.clone()) - y_h.clone()).powi_scalar(2).mean()
        + (online.q[1].forward(za) - y_h).powi_scalar(2).mean())
        * 0.5;
    let nb = neighbours(zbar, &b, hp, |x| target.q_target(x, hp.cost_ensemble), plain);
    let l_ch = contrastive_loss(z.narrow(0, 0, hp.subset), b.anchors, &nb, hp.eta, hp.nu, dev);
    let parts = [scalar(&l_low), scalar(&l_up), scalar(&l_qh), scalar(&l_ch)];
    (l_low + l_up + l_qh + l_ch * hp.delta, parts)
}
