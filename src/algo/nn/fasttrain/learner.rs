//! One trainable diffusion ε-network with its optimizer (and optionally its EMA copy), trained
//! by either engine behind one interface. Inputs arrive as host buffers (the trainers draw
//! them on the host from the job's generator anyway); checkpoint blobs keep the names and the
//! burn record format of the modules whichever engine trained them.

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Bytes, Device, Tensor};

use super::TrainEngine;
use super::adam::Adam;
use super::eps::{EpsLayout, EpsWork};
use super::flat::{flatten, unflatten};
use crate::algo::nn::resnet::{EpsNet, EpsNetShape};
use crate::algo::nn::{ema, tensor2};
use crate::algo::{TrainError, checkpoint};

fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

struct Fast {
    layout: EpsLayout,
    p: Vec<f32>,
    ema: Vec<f32>,
    adam: Adam,
    grad: Vec<f32>,
    work: EpsWork,
}

/// One minibatch of ε-regression: noisy actions, conditioning, diffusion time, the noise to
/// predict, optional per-row weights and dropout masks (one [rows × hidden] per block).
pub struct EpsBatch<'a> {
    pub rows: usize,
    pub noisy: &'a [f32],
    pub cond: &'a [f32],
    pub t: &'a [f32],
    pub target: &'a [f32],
    pub weights: Option<&'a [f32]>,
    pub masks: Option<&'a [Vec<f32>]>,
}

pub struct EpsLearner {
    net: EpsNet,
    ema: Option<EpsNet>,
    opt: ModuleOptimizer,
    fast: Option<Fast>,
    threads: usize,
}

impl EpsLearner {
    /// `net` lives on the autodiff device; `with_ema` keeps an EMA copy (initialized to `net`).
    pub fn new(
        engine: TrainEngine,
        net: EpsNet,
        (act, cond_in): (usize, usize),
        shape: &EpsNetShape,
        with_ema: bool,
    ) -> Result<Self, TrainError> {
        let fast = match engine {
            TrainEngine::Burn => None,
            TrainEngine::Fast => {
                let (layout, p) = EpsLayout::of(&net, act, cond_in, shape).map_err(compute)?;
                Some(Fast {
                    adam: Adam::new(p.len()),
                    grad: vec![0.0; p.len()],
                    ema: if with_ema { p.clone() } else { Vec::new() },
                    layout,
                    p,
                    work: EpsWork::default(),
                })
            }
        };
        Ok(Self {
            ema: with_ema.then(|| net.clone()),
            net,
            opt: AdamConfig::new().init(),
            fast,
            threads: rayon::current_num_threads(),
        })
    }

    /// One optimizer step at learning rate `lr`; returns the loss before the step.
    pub fn step(&mut self, lr: f64, b: EpsBatch<'_>, dev: &Device) -> Result<f64, TrainError> {
        let threads = self.threads;
        if let Some(f) = &mut self.fast {
            f.grad.fill(0.0);
            let masks = b.masks;
            f.layout
                .forward(&f.p, &mut f.work, b.noisy, b.cond, b.t, masks, b.rows, threads);
            let loss = f
                .layout
                .loss_backward(&f.p, &mut f.work, b.target, b.weights, masks, &mut f.grad, threads);
            f.adam.step(&mut f.p, &f.grad, lr);
            return Ok(loss);
        }
        let (rows, a, ci) = (b.rows, b.noisy.len() / b.rows.max(1), b.cond.len() / b.rows.max(1));
        let hidden = self.net.hidden();
        let masks = b
            .masks
            .map(|ms| ms.iter().map(|m| tensor2(m.clone(), [rows, hidden], dev)).collect());
        let eps = self.net.forward(
            tensor2(b.noisy.to_vec(), [rows, a], dev),
            tensor2(b.cond.to_vec(), [rows, ci], dev),
            tensor2(b.t.to_vec(), [rows, 1], dev),
            &masks,
        );
        let err = (eps - tensor2(b.target.to_vec(), [rows, a], dev))
            .powi_scalar(2)
            .sum_dim(1);
        let loss: Tensor<1> = match b.weights {
            Some(w) => (err * tensor2(w.to_vec(), [rows, 1], dev)).mean(),
            None => err.mean(),
        };
        let l = f64::from(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &self.net);
        self.net = self.opt.step(lr, self.net.clone(), grads);
        Ok(l)
    }

    /// Moves the EMA copy toward the online network by `tau` (no-op without one).
    pub fn ema_update(&mut self, tau: f64) {
        if let Some(f) = &mut self.fast {
            super::ema(&mut f.ema, &f.p, tau);
        } else if let Some(e) = self.ema.take() {
            self.ema = Some(ema::update(e, &self.net, tau));
        }
    }

    /// The online network as a burn module (with the fast engine's current parameters).
    pub fn net(&self) -> Result<EpsNet, TrainError> {
        match &self.fast {
            Some(f) => unflatten(self.net.clone(), &f.p).map_err(compute),
            None => Ok(self.net.clone()),
        }
    }

    /// The EMA network as a burn module (the online one when there is no EMA copy).
    pub fn ema_net(&self) -> Result<EpsNet, TrainError> {
        match (&self.fast, &self.ema) {
            (Some(f), Some(e)) => unflatten(e.clone(), &f.ema).map_err(compute),
            (None, Some(e)) => Ok(e.clone()),
            (_, None) => self.net(),
        }
    }

    /// ε for `rows` rows without dropout, on the host (fast engine) — `None` with the burn
    /// engine, whose callers use the module.
    pub fn eval_host(&mut self, noisy: &[f32], cond: &[f32], t: &[f32], rows: usize) -> Option<&[f32]> {
        let threads = self.threads;
        let f = self.fast.as_mut()?;
        f.layout.forward(&f.p, &mut f.work, noisy, cond, t, None, rows, threads);
        Some(&f.work.out)
    }

    /// Checkpoint blobs: `name` (module), `name_ema` (when kept), `name_opt` (optimizer).
    pub fn blobs(&self, name: &str) -> Result<Vec<(String, Vec<u8>)>, TrainError> {
        let mut out = vec![(name.to_string(), checkpoint::module_bytes(&self.net()?)?)];
        if self.ema.is_some() {
            out.push((format!("{name}_ema"), checkpoint::module_bytes(&self.ema_net()?)?));
        }
        let opt = match &self.fast {
            Some(f) => f.adam.to_bytes(),
            None => self.opt.into_bytes().map_err(compute)?.to_vec(),
        };
        out.push((format!("{name}_opt"), opt));
        Ok(out)
    }

    /// Restores what [`EpsLearner::blobs`] wrote.
    pub fn restore(&mut self, blobs: &[(String, Vec<u8>)], name: &str) -> Result<(), TrainError> {
        let b = |n: &str| checkpoint::blob(blobs, n);
        self.net = checkpoint::load_module(self.net.clone(), b(name)?)?;
        if let Some(e) = self.ema.take() {
            self.ema = Some(checkpoint::load_module(e, b(&format!("{name}_ema"))?)?);
        }
        let opt = b(&format!("{name}_opt"))?;
        match &mut self.fast {
            Some(f) => {
                f.p = flatten(&self.net).0;
                if let Some(e) = &self.ema {
                    f.ema = flatten(e).0;
                }
                f.adam =
                    Adam::from_bytes(opt, f.p.len()).map_err(|e| TrainError::Checkpoint(format!("`{name}`: {e}")))?;
            }
            None => {
                let fresh = std::mem::replace(&mut self.opt, AdamConfig::new().init());
                self.opt = load_burn_optimizer(fresh, opt, &format!("`{name}_opt`"))?;
            }
        }
        Ok(())
    }
}

/// burn's optimizer state from a checkpoint blob (`what` names it in errors); a state of the
/// fast engine is refused with the reason.
pub fn load_burn_optimizer(o: ModuleOptimizer, blob: &[u8], what: &str) -> Result<ModuleOptimizer, TrainError> {
    if Adam::is_fast_state(blob) {
        return Err(TrainError::Checkpoint(format!(
            "{what} was written by `train_engine: \"fast\"`; resume with the engine the job started with"
        )));
    }
    o.from_bytes(Bytes::from_bytes_vec(blob.to_vec())).map_err(compute)
}

/// Inverted-dropout masks for one forward, one [rows × hidden] per block, drawn from `rng` in
/// the order `resnet::masks` draws them (so both engines see the same masks), kept from step to
/// step so the paper-size actors (3 × 1024 × 256 per update) do not allocate and fault in
/// fresh pages every time.
#[derive(Debug, Default)]
pub struct HostMasks {
    bufs: Vec<Vec<f32>>,
}

impl HostMasks {
    /// Draws the masks for one forward; `None` (and no draws) for p = 0.
    pub fn draw(
        &mut self,
        blocks: usize,
        rows: usize,
        hidden: usize,
        p: f64,
        rng: &mut crate::rng::Rng,
    ) -> Option<&[Vec<f32>]> {
        if p <= 0.0 {
            return None;
        }
        self.bufs.resize_with(blocks, Vec::new);
        for b in &mut self.bufs[..blocks] {
            crate::algo::nn::fill_dropout_mask(b, rows * hidden, p, rng);
        }
        Some(&self.bufs[..blocks])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng;
    use rand::RngExt as _;

    /// Reused buffers draw exactly the masks fresh ones would, step after step.
    #[test]
    fn host_masks_are_the_fresh_draws() {
        let (mut a, mut b) = (rng(3), rng(3));
        let mut masks = HostMasks::default();
        for rows in [5, 9, 2] {
            let got = masks.draw(2, rows, 4, 0.25, &mut a).unwrap().to_vec();
            let want: Vec<Vec<f32>> = (0..2)
                .map(|_| crate::algo::nn::dropout_mask(rows * 4, 0.25, &mut b))
                .collect();
            assert_eq!(got, want);
        }
        assert!(masks.draw(2, 5, 4, 0.0, &mut a).is_none());
        assert_eq!(a.random::<u64>(), b.random::<u64>(), "p = 0 draws nothing");
    }

    #[test]
    fn blobs_round_trip_per_engine_and_the_other_engine_is_refused() {
        let dev = Device::flex().autodiff();
        let shape = EpsNetShape {
            hidden: 8,
            blocks: 1,
            time_dim: 4,
            cond_dim: 4,
            dropout: 0.0,
        };
        let net = || EpsNet::new(2, 3, &shape, &mut rng(1), &dev);
        let mut fast = EpsLearner::new(TrainEngine::Fast, net(), (2, 3), &shape, true).unwrap();
        let rows = 4;
        let (x, c, t) = (vec![0.1f32; rows * 2], vec![0.2f32; rows * 3], vec![1.0f32; rows]);
        let b = EpsBatch {
            rows,
            noisy: &x,
            cond: &c,
            t: &t,
            target: &x,
            weights: None,
            masks: None,
        };
        fast.step(1e-3, b, &dev).unwrap();
        fast.ema_update(0.5);
        let blobs = fast.blobs("pi").unwrap();
        let mut again = EpsLearner::new(TrainEngine::Fast, net(), (2, 3), &shape, true).unwrap();
        again.restore(&blobs, "pi").unwrap();
        assert_eq!(again.blobs("pi").unwrap(), blobs);
        let mut burn = EpsLearner::new(TrainEngine::Burn, net(), (2, 3), &shape, true).unwrap();
        let err = burn
            .restore(&blobs, "pi")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("resume with the engine"), "{err}");
        let burn_blobs = EpsLearner::new(TrainEngine::Burn, net(), (2, 3), &shape, true)
            .unwrap()
            .blobs("pi")
            .unwrap();
        let err = again
            .restore(&burn_blobs, "pi")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("fast training engine"), "{err}");
    }
}
