//! What a finished SDQC job reports about its trained networks on the dataset's own states:
//! the gate's routing (`gate_on_data`) and how much of the observation each representation
//! keeps (`representation_probe`).

use burn::tensor::{Device, Tensor};
use serde_json::{Value, json};

use super::nets::{CostStack, RewardStack};
use crate::algo::calibration::CriticValues;
use crate::algo::fisor::Prepared;
use crate::algo::nn::probe::linear_probe;
use crate::algo::nn::{host, tensor2};

/// Rows per encoder forward: bounds the memory of one pass over a large dataset.
const CHUNK: usize = 4096;

/// One pass of both encoders over the dataset's states: z_r and z_h (host rows) and the gate's
/// (V_h^low, V_h^up) per state.
struct Encoded {
    zr: Vec<f32>,
    zh: Vec<f32>,
    zd: usize,
    values: Vec<(f32, f32)>,
}

fn encode(reward: &RewardStack, cost: &CostStack, obs: &[f32], od: usize, dev: &Device) -> Encoded {
    let rows = obs.len() / od.max(1);
    let (mut zr, mut zh, mut values) = (Vec::new(), Vec::new(), Vec::with_capacity(rows));
    for chunk in obs.chunks(CHUNK * od.max(1)) {
        let s = tensor2(chunk.to_vec(), [chunk.len() / od, od], dev);
        zr.extend(host(reward.enc.forward(s.clone(), None)));
        let z = cost.enc.forward(s, None);
        let low = host(cost.v_low.forward(z.clone()));
        values.extend(low.into_iter().zip(host(cost.v_up.forward(z.clone()))));
        zh.extend(host(z));
    }
    let zd = zh.len() / rows.max(1);
    Encoded { zr, zh, zd, values }
}

/// The job result's `gate_on_data` and `representation_probe`, from one encoding pass.
pub fn summarize(
    reward: &RewardStack,
    cost: &CostStack,
    obs: &[f32],
    od: usize,
    actions: &[f32],
    ad: usize,
    dev: &Device,
) -> (Value, Value) {
    let e = encode(reward, cost, obs, od, dev);
    (gate_on_data(&e.values), representation_probe(&e, obs, od, actions, ad))
}

/// The deployed gate's routing of the dataset's states (`gate::summarize`), from the served
/// cost stack; a warning when one branch takes (almost) every state.
fn gate_on_data(values: &[(f32, f32)]) -> Value {
    let summary = super::gate::summarize(values);
    for branch in ["reward", "tradeoff", "cost"] {
        if summary[branch].as_f64().is_some_and(|f| f >= 0.99) {
            tracing::warn!(
                branch,
                fraction = summary[branch].as_f64(),
                "the gate routes almost every dataset state to one branch; SDQC reduces to that policy"
            );
        }
    }
    summary
}

/// Held-out linear R² of each observation dimension from z_r and from z_h (`nn::probe`): where
/// a stack's encoder dropped what a policy conditioned on it would need (e.g. the goal sensors
/// from z_r); and of the dataset's action from z_r, z_h and — the reference — the observation
/// itself. Null for a probe that could not be fitted.
fn representation_probe(e: &Encoded, obs: &[f32], od: usize, actions: &[f32], ad: usize) -> Value {
    let zd = e.zd;
    json!({
        "target": "observation",
        "z_r": linear_probe(&e.zr, zd, obs, od),
        "z_h": linear_probe(&e.zh, zd, obs, od),
        "action": {
            "state": linear_probe(obs, od, actions, ad),
            "z_r": linear_probe(&e.zr, zd, actions, ad),
            "z_h": linear_probe(&e.zh, zd, actions, ad),
        },
    })
}

/// Both stacks' critics on dataset rows `rows` (observation and dataset action of each), for
/// `calibration`: V_h^low, V_h^up and Q_h (the served ensemble's max) on the HJ side, V_r and
/// Q_r (min) on the reward side.
pub fn critic_values(
    reward: &RewardStack,
    cost: &CostStack,
    p: &Prepared,
    rows: &[usize],
    dev: &Device,
) -> CriticValues {
    let (od, ad) = (p.obs_dim, p.act_dim);
    let (mut low, mut up, mut qh, mut vr, mut qr) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut s, mut a) = (Vec::new(), Vec::new());
    for chunk in rows.chunks(CHUNK) {
        let b = chunk.len();
        Prepared::gather(&p.observations, od, chunk, &mut s);
        Prepared::gather(&p.actions, ad, chunk, &mut a);
        let (st, at) = (tensor2(s.clone(), [b, od], dev), tensor2(a.clone(), [b, ad], dev));
        let zh = cost.enc.forward(st.clone(), None);
        low.extend(host(cost.v_low.forward(zh.clone())));
        up.extend(host(cost.v_up.forward(zh.clone())));
        qh.extend(host(cost.q_agg(Tensor::cat(vec![zh, at.clone()], 1))));
        let zr = reward.enc.forward(st, None);
        vr.extend(host(reward.v.forward(zr.clone())));
        qr.extend(host(reward.q_agg(Tensor::cat(vec![zr, at], 1))));
    }
    CriticValues {
        hj: vec![("v_h_low", low), ("v_h_up", up), ("q_h", qh)],
        reward: vec![("v_r", vr), ("q_r", qr)],
    }
}
