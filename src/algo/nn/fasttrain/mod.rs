//! The training fast path for the diffusion ε-networks: the network's parameters as one flat
//! f32 vector, a hand-written forward/backward on GEMM and vectorized host kernels (the same
//! ones the inference fast path uses), and Adam with burn's update rule. burn's autodiff pays a
//! fixed cost per tensor op that dominates at these sizes (hundreds of small ops per step);
//! here a step is a dozen GEMMs over reused buffers.
//!
//! The burn modules stay the system of record: checkpoints and artifacts hold burn records,
//! written from the flat vector at checkpoint time (`flat::unflatten`), so serving, evaluation
//! of checkpoints and the burn engine read them unchanged. The golden test holds the gradients
//! to burn autodiff's within 1e-4 relative (different kernels, different summation order).

pub mod adam;
pub mod eps;
pub mod flat;
pub mod learner;
pub mod mlp;

/// The fast engines' flat parameters (or their optimizer state) do not match the burn module
/// they are read from or written to: a checkpoint from another engine or shape.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LayoutError {
    #[error("flat parameters: {got} values for a module with {expected}")]
    ParamCount { got: usize, expected: usize },
    #[error("{what} parameter layout {got:?} differs from the fast engine's {expected:?}")]
    Layout {
        what: &'static str,
        got: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error(
        "optimizer state was not written by the fast training engine (a checkpoint of `train_engine: \"burn\"`? resume with the engine the job started with)"
    )]
    ForeignOptimizerState,
    #[error("optimizer state holds {got} parameters ({bytes} bytes); the network has {expected}")]
    OptimizerSize { got: usize, bytes: usize, expected: usize },
}

/// Which implementation trains the diffusion policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainEngine {
    /// Flat f32 parameters, hand-written backward on GEMM (default).
    #[default]
    Fast,
    /// burn autodiff on the configured backend (the reference).
    Burn,
}

/// p̄ ← (1 − τ)·p̄ + τ·p (target / EMA parameters), in the order burn's `ema::update` computes it.
pub fn ema(target: &mut [f32], online: &[f32], tau: f64) {
    let (keep, take) = ((1.0 - tau) as f32, tau as f32);
    for (t, o) in target.iter_mut().zip(online) {
        *t = *t * keep + *o * take;
    }
}

/// Test aids shared by the golden tests of the fast path.
#[cfg(test)]
pub(crate) mod testing {
    use burn::module::{Module, ModuleVisitor, Param};
    use burn::tensor::{Gradients, Tensor};

    struct Grads<'a>(&'a Gradients, Vec<f32>);

    impl ModuleVisitor for Grads<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let v = param.val();
            let n = v.shape().num_elements();
            self.1.extend(
                v.grad(self.0)
                    .map(crate::algo::nn::host)
                    .unwrap_or_else(|| vec![0.0; n]),
            );
        }
    }

    /// burn autodiff's gradient of every parameter of `m`, in visit order (zeros where none).
    pub fn grads_of<M: Module>(m: &M, grads: &Gradients) -> Vec<f32> {
        let mut v = Grads(grads, Vec::new());
        m.visit(&mut v);
        v.1
    }

    /// max |a − b| / max |b| (b the reference).
    pub fn rel_err(a: &[f32], b: &[f32]) -> f32 {
        let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
        a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }
}
