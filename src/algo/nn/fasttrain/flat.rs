//! A burn module's float parameters as one flat host vector (in the module's visit order) and
//! back; parameter ids, shapes and devices are kept, so records written after a round trip are
//! the module's own.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};

use crate::algo::nn::host;

struct Collect {
    values: Vec<f32>,
    sizes: Vec<usize>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = host(param.val());
        self.sizes.push(v.len());
        self.values.extend(v);
    }
}

/// The parameters of `m` concatenated in visit order, and each parameter's length.
pub fn flatten<M: Module>(m: &M) -> (Vec<f32>, Vec<usize>) {
    let mut c = Collect {
        values: Vec::new(),
        sizes: Vec::new(),
    };
    m.visit(&mut c);
    (c.values, c.sizes)
}

struct Write<'a> {
    flat: &'a [f32],
    at: usize,
}

impl ModuleMapper for Write<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| {
            let shape = t.shape();
            let n = shape.num_elements();
            let end = (self.at + n).min(self.flat.len());
            let values = self.flat[self.at..end].to_vec();
            self.at = end;
            if values.len() != n {
                return t; // caller checked the total length; unreachable in practice
            }
            let grad = t.is_require_grad();
            let fresh = Tensor::from_data(TensorData::new(values, shape), &t.device());
            if grad { fresh.require_grad() } else { fresh }
        })
    }
}

/// `m` with its parameters replaced, in visit order, by `flat` (which must hold exactly as
/// many values as `m` has parameters).
pub fn unflatten<M: Module>(m: M, flat: &[f32]) -> Result<M, super::LayoutError> {
    if m.num_params() != flat.len() {
        return Err(super::LayoutError::ParamCount {
            got: flat.len(),
            expected: m.num_params(),
        });
    }
    Ok(m.map(&mut Write { flat, at: 0 }))
}
