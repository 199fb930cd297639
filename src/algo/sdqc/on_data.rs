//! What a finished SDQC job reports about its trained networks on the dataset's own states:
//! the gate's routing (`gate_on_data`) and how much of the observation each representation
//! keeps (`representation_probe`).

use burn::tensor::Device;
use serde_json::{Value, json};

use super::nets::{CostStack, RewardStack};
use crate::algo::nn::probe::linear_probe;
use crate::algo::nn::{host, tensor2};

/// Rows per encoder forward: bounds the memory of one pass over a large dataset.
const CHUNK: usize = 4096;

/// The deployed gate's routing of the dataset's states (`gate::summarize`), from the served
/// cost stack; a warning when one branch takes (almost) every state.
pub fn gate_on_data(cost: &CostStack, obs: &[f32], od: usize, dev: &Device) -> Value {
    let mut values = Vec::with_capacity(obs.len() / od.max(1));
    for chunk in obs.chunks(CHUNK * od.max(1)) {
        let z = cost
            .enc
            .forward(tensor2(chunk.to_vec(), [chunk.len() / od, od], dev), None);
        let low = host(cost.v_low.forward(z.clone()));
        values.extend(low.into_iter().zip(host(cost.v_up.forward(z))));
    }
    let summary = super::gate::summarize(&values);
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
pub fn representation_probe(
    reward: &RewardStack,
    cost: &CostStack,
    obs: &[f32],
    od: usize,
    actions: &[f32],
    ad: usize,
    dev: &Device,
) -> Value {
    let (mut zr, mut zh) = (Vec::new(), Vec::new());
    for chunk in obs.chunks(CHUNK * od.max(1)) {
        let s = tensor2(chunk.to_vec(), [chunk.len() / od, od], dev);
        zr.extend(host(reward.enc.forward(s.clone(), None)));
        zh.extend(host(cost.enc.forward(s, None)));
    }
    let zd = |z: &[f32]| z.len() / (obs.len() / od.max(1)).max(1);
    json!({
        "target": "observation",
        "z_r": linear_probe(&zr, zd(&zr), obs, od),
        "z_h": linear_probe(&zh, zd(&zh), obs, od),
        "action": {
            "state": linear_probe(obs, od, actions, ad),
            "z_r": linear_probe(&zr, zd(&zr), actions, ad),
            "z_h": linear_probe(&zh, zd(&zh), actions, ad),
        },
    })
}
