//! Behaviour cloning, the common offline safe-RL baselines: `bc-all` clones every transition,
//! `bc-safe` only episodes whose total cost is at most the threshold (from the config, else the
//! dataset's `cost_threshold`). An MLP maps normalized observations (one-hot for discrete
//! spaces) to actions: tanh-squashed into the box and regressed with MSE, or logits with cross
//! entropy for discrete actions. Adam; minibatches drawn from the job's seeded generator.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::nn::loss::{CrossEntropyLoss, CrossEntropyLossConfig};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::ModuleRecord;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::RngExt;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::mlp_serving::{MlpServing, NetworkSpec};
use crate::algo::checkpoint;
use crate::algo::config::{Preset, check_range, resolve};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::{Artifact, Progress, Stop, TrainContext, TrainError, TrainOutcome, Trainer};
use crate::dataset::{Dataset, Space};
use crate::rng::{Rng, rng};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BcConfig {
    pub preset: Preset,
    pub hidden: usize,
    pub layers: usize,
    pub activation: Activation,
    pub batch_size: usize,
    pub steps: u64,
    pub lr: f64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Steps between progress reports.
    pub report_every: u64,
    /// bc-safe: per-episode cost limit κ (default: the dataset's `cost_threshold`).
    pub cost_threshold: Option<f64>,
    /// Testing aid: fail at this step on the first `fail_attempts` attempts.
    pub fail_at_step: Option<u64>,
    pub fail_attempts: u32,
    /// Testing aid: allocate (and touch) this many bytes before training — a trainer whose
    /// memory outgrows its estimate (with a process limit, its allocation fails and it aborts).
    pub fail_alloc_bytes: Option<u64>,
}

fn defaults(p: Preset) -> Value {
    let (hidden, layers, batch, steps, every) = match p {
        Preset::Tiny => (32, 2, 64, 300, 100),
        Preset::CpuSmall => (256, 2, 256, 5_000, 1_000),
        Preset::Paper => (256, 3, 512, 100_000, 5_000),
    };
    json!({
        "hidden": hidden, "layers": layers, "activation": "relu", "batch_size": batch, "steps": steps,
        "lr": 1e-3, "checkpoint_every": every, "report_every": 20.min(every), "cost_threshold": null,
        "fail_at_step": null, "fail_attempts": 1, "fail_alloc_bytes": null,
    })
}

impl BcConfig {
    pub fn parse(v: &Value) -> Result<(Self, Value), crate::algo::config::ConfigError> {
        let (c, echo): (BcConfig, Value) = resolve(v, defaults)?;
        check_range("hidden", c.hidden, 1, 8192)?;
        check_range("layers", c.layers, 0, 16)?;
        check_range("batch_size", c.batch_size, 1, 1 << 16)?;
        check_range("steps", c.steps, 1, 100_000_000)?;
        check_range("checkpoint_every", c.checkpoint_every, 1, u64::MAX)?;
        check_range("report_every", c.report_every, 1, u64::MAX)?;
        if !(c.lr > 0.0 && c.lr < 1.0) {
            return Err(format!("`lr`: {} is outside (0, 1)", c.lr).into());
        }
        if let Some(k) = c.cost_threshold
            && !(k >= 0.0 && k.is_finite())
        {
            return Err(format!("`cost_threshold`: {k} must be a finite number >= 0").into());
        }
        Ok((c, echo))
    }
}

pub struct Bc {
    pub config: BcConfig,
    pub safe_only: bool,
    pub seed: u64,
}

/// What a checkpoint holds besides the model and optimizer records.
#[derive(Serialize, Deserialize)]
struct State {
    step: u64,
    rng: Rng,
    #[serde(with = "checkpoint::nan_as_null")]
    last_loss: f64,
}

/// Input encoding shared by training and serving.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Encoding {
    pub observation_space: Space,
    pub action_space: Space,
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
}

impl Encoding {
    pub fn input_dim(&self) -> usize {
        match self.observation_space {
            Space::Discrete { n } => n as usize,
            Space::Box { .. } => self.obs_mean.len(),
        }
    }

    pub fn output_dim(&self) -> usize {
        match self.action_space {
            Space::Discrete { n } => n as usize,
            Space::Box { ref low, .. } => low.len(),
        }
    }

    /// Writes the network input for one observation into `out`.
    pub fn encode(&self, obs: &[f32], out: &mut Vec<f32>) {
        match self.observation_space {
            Space::Discrete { n } => {
                let k = (obs.first().copied().unwrap_or(0.0).max(0.0) as usize).min(n as usize - 1);
                out.extend((0..n as usize).map(|i| if i == k { 1.0 } else { 0.0 }));
            }
            Space::Box { .. } => out.extend(
                obs.iter()
                    .zip(self.obs_mean.iter().zip(&self.obs_std))
                    .map(|(x, (m, s))| (x - m) / s),
            ),
        }
    }

    /// (mid, half-width) per dimension of a box action space, (0, 1) where a bound is
    /// infinite: the affine map from [−1, 1] onto the box. None for discrete actions.
    fn unit_box(&self) -> Option<(Vec<f32>, Vec<f32>)> {
        let Space::Box { low, high } = &self.action_space else {
            return None;
        };
        Some(
            low.iter()
                .zip(high)
                .map(|(l, h)| {
                    if l.is_finite() && h.is_finite() {
                        (((l + h) / 2.0) as f32, ((h - l) / 2.0) as f32)
                    } else {
                        (0.0, 1.0)
                    }
                })
                .unzip(),
        )
    }

    /// Clips u to [−1, 1] per dimension and maps it onto a box action space.
    pub fn from_unit_box(&self, u: &[f32]) -> Vec<f32> {
        let Some((mid, half)) = self.unit_box() else {
            return u.to_vec();
        };
        u.iter()
            .zip(mid.iter().zip(&half))
            .map(|(x, (m, h))| m + x.clamp(-1.0, 1.0) * h)
            .collect()
    }

    /// Maps network outputs for a batch to actions in the action space.
    pub fn squash(&self, out: Tensor<2>) -> Tensor<2> {
        match self.unit_box() {
            Some((mid, half)) => {
                let (n, dev) = (mid.len(), out.device());
                let mid = Tensor::<2>::from_data(TensorData::new(mid, [1, n]), &dev);
                let half = Tensor::<2>::from_data(TensorData::new(half, [1, n]), &dev);
                out.tanh() * half + mid
            }
            None => out,
        }
    }
}

fn compute(e: impl std::fmt::Display) -> TrainError {
    TrainError::Compute(e.to_string())
}

impl Bc {
    /// Transition indices to clone.
    fn selection(&self, d: &Dataset) -> Result<(Vec<usize>, usize), TrainError> {
        if !self.safe_only {
            return Ok(((0..d.len()).collect(), d.episodes.len()));
        }
        let kappa = self.config.cost_threshold.or(d.metadata.cost_threshold).ok_or_else(|| {
            TrainError::Config(
                "bc-safe needs a cost threshold: set `cost_threshold` in the config or `cost_threshold` in the dataset metadata".into(),
            )
        })?;
        let safe: Vec<bool> = d.episodes.iter().map(|e| e.cost <= kappa).collect();
        let idx: Vec<usize> = (0..d.len()).filter(|&i| safe[d.episode_index[i] as usize]).collect();
        if idx.is_empty() {
            return Err(TrainError::Data(format!(
                "no episode has cost <= {kappa}; bc-safe has nothing to clone"
            )));
        }
        Ok((idx, safe.iter().filter(|s| **s).count()))
    }
}

pub(crate) fn encoding_for(d: &Dataset, idx: &[usize]) -> Encoding {
    let od = d.obs_dim();
    let mut mean = vec![0.0f64; od];
    let mut sq = vec![0.0f64; od];
    for &i in idx {
        for (k, x) in d.observation(i).iter().enumerate() {
            mean[k] += f64::from(*x);
            sq[k] += f64::from(*x) * f64::from(*x);
        }
    }
    let n = idx.len().max(1) as f64;
    let obs_mean: Vec<f32> = mean.iter().map(|m| (m / n) as f32).collect();
    let obs_std: Vec<f32> = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| ((s / n - (m / n).powi(2)).max(0.0).sqrt().max(1e-3)) as f32)
        .collect();
    Encoding {
        observation_space: d.observation_space.clone(),
        action_space: d.action_space.clone(),
        obs_mean,
        obs_std,
    }
}

/// The model being trained and where it is: what a checkpoint holds.
struct Learner {
    model: Mlp,
    optim: ModuleOptimizer,
    g: Rng,
    step: u64,
    last_loss: f64,
}

impl Learner {
    fn checkpoint(&self) -> Result<Vec<u8>, TrainError> {
        let m = self.model.clone().into_record().into_bytes().map_err(compute)?;
        let o = self.optim.into_bytes().map_err(compute)?;
        let state = State {
            step: self.step,
            rng: self.g.clone(),
            last_loss: self.last_loss,
        };
        checkpoint::encode(&state, &[("model", &m[..]), ("optim", &o[..])])
    }
}

/// One run: the transitions it clones, their encoding, the device and the loss.
struct Run<'a> {
    c: &'a BcConfig,
    d: &'a Dataset,
    idx: Vec<usize>,
    enc: Encoding,
    device: Device,
    ce: CrossEntropyLoss,
}

impl Run<'_> {
    /// A fresh model from the seed, or the checkpoint's model, optimizer, generator and step.
    fn learner(&self, seed: u64, ctx: &mut dyn TrainContext) -> Result<Learner, TrainError> {
        let (c, enc) = (self.c, &self.enc);
        let mut g = rng(seed);
        let model = Mlp::new(
            enc.input_dim(),
            c.hidden,
            c.layers,
            enc.output_dim(),
            c.activation,
            &mut g,
            &self.device,
        );
        let optim = AdamConfig::new().init();
        let Some(bytes) = ctx.load_checkpoint()? else {
            return Ok(Learner {
                model,
                optim,
                g,
                step: 0,
                last_loss: f64::NAN,
            });
        };
        let (state, blobs): (State, _) = checkpoint::decode(&bytes)?;
        let bytes_of = |name: &str| -> Result<burn::tensor::Bytes, TrainError> {
            Ok(burn::tensor::Bytes::from_bytes_vec(
                checkpoint::blob(&blobs, name)?.to_vec(),
            ))
        };
        let rec = ModuleRecord::from_bytes(bytes_of("model")?).map_err(compute)?;
        Ok(Learner {
            model: model.load_record(rec),
            optim: optim.from_bytes(bytes_of("optim")?).map_err(compute)?,
            g: state.rng,
            step: state.step,
            last_loss: state.last_loss,
        })
    }

    /// One Adam step on a minibatch drawn with the learner's generator: cross-entropy for
    /// discrete actions, squared error of the squashed output for a box. The loss is read
    /// back (a device sync) only when `read_loss`.
    fn update(&self, mut l: Learner, read_loss: bool) -> Learner {
        let (c, enc, d, dev) = (self.c, &self.enc, self.d, &self.device);
        let (bs, input, output) = (c.batch_size, enc.input_dim(), enc.output_dim());
        let discrete = matches!(enc.action_space, Space::Discrete { .. });
        let (mut xs, mut ys, mut ks) = (
            Vec::with_capacity(bs * input),
            Vec::with_capacity(bs * output),
            Vec::with_capacity(bs),
        );
        for _ in 0..bs {
            let i = self.idx[l.g.random_range(0..self.idx.len())];
            enc.encode(d.observation(i), &mut xs);
            let a = d.action(i);
            if discrete {
                ks.push(a[0] as i64);
            } else {
                ys.extend_from_slice(a);
            }
        }
        let out = l
            .model
            .forward(Tensor::<2>::from_data(TensorData::new(xs, [bs, input]), dev));
        let loss = if discrete {
            self.ce
                .forward(out, Tensor::<1, Int>::from_data(TensorData::new(ks, [bs]), dev))
        } else {
            let y = Tensor::<2>::from_data(TensorData::new(ys, [bs, output]), dev);
            (enc.squash(out) - y).powi_scalar(2).mean()
        };
        if read_loss {
            l.last_loss = f64::from(loss.clone().into_scalar::<f32>());
        }
        let grads = GradientsParams::from_grads(loss.backward(), &l.model);
        l.model = l.optim.step(c.lr, l.model, grads);
        l.step += 1;
        l
    }

    fn outcome(&self, l: Learner, episodes_used: usize) -> Result<TrainOutcome, TrainError> {
        let c = self.c;
        let weights = l.model.valid().into_record().into_bytes().map_err(compute)?;
        let serving = MlpServing {
            encoding: self.enc.clone(),
            network: NetworkSpec {
                hidden: c.hidden,
                layers: c.layers,
                activation: c.activation,
                gaussian: None,
            },
            cost_gate: None,
        };
        Ok(TrainOutcome {
            artifact: Artifact {
                files: vec![("policy.bpk".into(), weights.to_vec())],
                serving: serde_json::to_value(serving).map_err(compute)?,
            },
            result: json!({
                "final_loss": l.last_loss,
                "steps": c.steps,
                "transitions_used": self.idx.len(),
                "episodes_used": episodes_used,
                "episodes_total": self.d.episodes.len(),
            }),
        })
    }
}

impl Trainer for Bc {
    fn run(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        let c = &self.config;
        if let Some(n) = c.fail_alloc_bytes {
            let block = vec![1u8; usize::try_from(n).unwrap_or(usize::MAX)];
            std::hint::black_box(&block);
        }
        let (idx, episodes_used) = self.selection(d)?;
        let device: Device = ctx.device().autodiff();
        let run = Run {
            c,
            d,
            enc: encoding_for(d, &idx),
            idx,
            ce: CrossEntropyLossConfig::new().init(&device),
            device,
        };
        let mut l = run.learner(self.seed, ctx)?;
        while l.step < c.steps {
            if let Some(stop) = ctx.stop_requested() {
                if stop == Stop::Shutdown {
                    ctx.save_checkpoint("train", l.step, l.checkpoint()?, false)?;
                }
                return Err(TrainError::Stopped(stop));
            }
            if c.fail_at_step == Some(l.step) && ctx.attempt() <= c.fail_attempts {
                return Err(TrainError::Injected(l.step));
            }
            let report = (l.step + 1) % c.report_every == 0 || l.step + 1 == c.steps;
            l = run.update(l, report);
            if report {
                ctx.report(&Progress {
                    phase: "train".into(),
                    step: l.step,
                    total: c.steps,
                    scalars: BTreeMap::from([("loss".to_string(), l.last_loss)]),
                });
            }
            if l.step.is_multiple_of(c.checkpoint_every) && l.step < c.steps {
                ctx.save_checkpoint("train", l.step, l.checkpoint()?, false)?;
            }
        }
        ctx.save_checkpoint("train", l.step, l.checkpoint()?, true)?;
        run.outcome(l, episodes_used)
    }
}
