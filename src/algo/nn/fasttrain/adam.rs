//! Adam over a flat parameter vector, with burn's `AdamConfig::new()` defaults and update
//! rule: m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², p ← p − lr·m·√(1−β₂ᵗ)/(1−β₁ᵗ) /
//! (√v + ε·√(1−β₂ᵗ)).

const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;
const EPSILON: f32 = 1e-5;
/// Leads the serialized state, so a checkpoint of the other engine is told apart.
const MAGIC: &[u8; 8] = b"WADAM001";

#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    time: u32,
}

impl Adam {
    pub fn new(n: usize) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            time: 0,
        }
    }

    pub fn step(&mut self, params: &mut [f32], grad: &[f32], lr: f64) {
        self.time += 1;
        let t = self.time as i32;
        let bc2 = (1.0 - BETA2.powi(t)).sqrt();
        let factor = bc2 / (1.0 - BETA1.powi(t));
        let eps = EPSILON * bc2;
        let lr = lr as f32;
        for (((p, g), m), v) in params.iter_mut().zip(grad).zip(&mut self.m).zip(&mut self.v) {
            *m = *m * BETA1 + *g * (1.0 - BETA1);
            *v = *v * BETA2 + *g * *g * (1.0 - BETA2);
            *p -= lr * (*m * factor / (v.sqrt() + eps));
        }
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(16 + 8 * self.m.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&self.time.to_le_bytes());
        out.extend_from_slice(&(self.m.len() as u32).to_le_bytes());
        for x in self.m.iter().chain(&self.v) {
            out.extend_from_slice(&x.to_le_bytes());
        }
        out
    }

    /// Whether `b` is a state written by [`Adam::to_bytes`] (the fast engine's).
    pub fn is_fast_state(b: &[u8]) -> bool {
        b.starts_with(MAGIC)
    }

    /// The state written by [`Adam::to_bytes`] for `n` parameters.
    pub fn from_bytes(b: &[u8], n: usize) -> Result<Self, super::LayoutError> {
        if b.len() < 16 || &b[..8] != MAGIC {
            return Err(super::LayoutError::ForeignOptimizerState);
        }
        let word = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        let (time, len) = (word(8), word(12) as usize);
        if len != n || b.len() != 16 + 8 * n {
            return Err(super::LayoutError::OptimizerSize {
                got: len,
                bytes: b.len(),
                expected: n,
            });
        }
        let vals: Vec<f32> = b[16..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let (m, v) = vals.split_at(n);
        Ok(Self {
            m: m.to_vec(),
            v: v.to_vec(),
            time,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::optim::{AdamConfig, GradientsParams};
    use burn::tensor::{Device, Tensor};

    use crate::algo::nn::fasttrain::flat::flatten;
    use crate::algo::nn::mlp::linear;
    use crate::rng::rng;

    #[test]
    fn matches_burns_adam_and_round_trips() {
        let dev = Device::flex().autodiff();
        let mut lin = linear(3, 2, &mut rng(1), &dev);
        let mut opt = AdamConfig::new().init();
        let (mut flat, _) = flatten(&lin);
        let mut ours = Adam::new(flat.len());
        let x = Tensor::<2>::from_floats([[0.5, -1.0, 2.0], [1.5, 0.25, -0.75]], &dev);
        for step in 0..5 {
            let loss = lin.forward(x.clone()).powi_scalar(2).sum();
            let grads = loss.backward();
            let g: Vec<f32> = [
                lin.weight.grad(&grads).map(crate::algo::nn::host),
                lin.bias
                    .as_ref()
                    .and_then(|b| b.grad(&grads))
                    .map(crate::algo::nn::host),
            ]
            .into_iter()
            .flatten()
            .flatten()
            .collect();
            ours.step(&mut flat, &g, 1e-2);
            let gp = GradientsParams::from_grads(grads, &lin);
            lin = opt.step(1e-2, lin, gp);
            let (theirs, _) = flatten(&lin);
            for (a, b) in flat.iter().zip(&theirs) {
                assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "step {step}: {a} vs {b}");
            }
            flat = theirs; // keep the two on the same iterate
        }
        let back = Adam::from_bytes(&ours.to_bytes(), flat.len()).unwrap();
        assert_eq!(back, ours);
        assert!(Adam::from_bytes(&ours.to_bytes(), flat.len() + 1).is_err());
        assert!(Adam::from_bytes(b"not an adam state", flat.len()).is_err());
        let _ = lin.num_params();
    }
}
