//! Exponential moving averages of parameters (target networks): p̄ ← (1 − τ)·p̄ + τ·p.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;

struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        // Detach before reshaping: an op on a live parameter whose result never reaches a
        // backward pass stays in the autodiff graph and every later backward pays for it.
        let v = param.val().detach();
        let n = v.shape().num_elements();
        self.0.push(v.reshape([n]));
    }
}

struct Lerp {
    online: std::vec::IntoIter<Tensor<1>>,
    tau: f64,
}

impl ModuleMapper for Lerp {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(src) = self.online.next() else { return param };
        param.map(|t| {
            let shape = t.shape();
            let src: Tensor<D> = src.reshape(shape).to_device(&t.device());
            (t.detach() * (1.0 - self.tau) + src * self.tau).detach()
        })
    }
}

/// Moves `target` toward `online` (same module type and layout) by `tau`.
pub fn update<M: Module>(target: M, online: &M, tau: f64) -> M {
    let mut c = Collect(Vec::new());
    online.visit(&mut c);
    target.map(&mut Lerp {
        online: c.0.into_iter(),
        tau,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::nn::mlp::{Activation, Mlp};
    use crate::algo::nn::{host, tensor2};
    use crate::rng::rng;

    #[test]
    fn ema_moves_the_target_by_tau() {
        let dev = burn::tensor::Device::flex();
        let online = Mlp::new(2, 3, 1, 1, Activation::Mish, &mut rng(1), &dev);
        let target = Mlp::new(2, 3, 1, 1, Activation::Mish, &mut rng(2), &dev);
        let x = tensor2(vec![0.3, -0.2], [1, 2], &dev);
        // τ = 1 copies the online network; τ = 0 keeps the target.
        let same = update(target.clone(), &online, 1.0);
        assert_eq!(host(same.forward(x.clone())), host(online.forward(x.clone())));
        let kept = update(target.clone(), &online, 0.0);
        assert_eq!(host(kept.forward(x.clone())), host(target.forward(x.clone())));
        // Parameters are averaged elementwise: check one weight through a visitor.
        struct First(Option<Vec<f32>>);
        impl ModuleVisitor for First {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                if self.0.is_none() {
                    self.0 = Some(host(p.val()));
                }
            }
        }
        let get = |m: &Mlp| {
            let mut f = First(None);
            m.visit(&mut f);
            f.0.unwrap()
        };
        let mixed = update(target.clone(), &online, 0.005);
        let (t0, o0, m0) = (get(&target), get(&online), get(&mixed));
        for i in 0..t0.len() {
            assert!((m0[i] - (0.995 * t0[i] + 0.005 * o0[i])).abs() < 1e-6);
        }
    }
}
