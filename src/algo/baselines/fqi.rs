//! Fitted Q iteration and fitted Q evaluation over a finite action set (BPLC's best response
//! and its off-policy evaluation; Le et al.'s fittedq.py and
//! fitted_off_policy_evaluation.py): a ReLU MLP maps an encoded state to one value per action
//! and per head. Each round freezes the network, computes every transition's target
//!
//!   y_h = (1−γ)·r_h + γ·mask·Q_h(s', a')   with a' = argmax_a Q_h(s', a) (FQI) or π(s') (FQE)
//!
//! and then takes `steps_per_round` Adam steps on the squared error at the taken action
//! (warm-started from the previous round: neural FQI as Le et al. run it). The (1−γ) factor
//! keeps values on the per-step scale of the rewards, so (1−γ)-normalized returns read off
//! directly. Training runs on the fast path's flat-parameter MLP (`nn::fasttrain::mlp`);
//! the network is a `nn::mlp::Mlp` in visit order, so artifacts are ordinary burn records.

use rand::RngExt;

use crate::algo::Stop;
use crate::algo::nn::fasttrain::LayoutError;
use crate::algo::nn::fasttrain::adam::Adam;
use crate::algo::nn::fasttrain::flat::{flatten, unflatten};
use crate::algo::nn::fasttrain::mlp::{MlpLayout, MlpWork};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::rng::{Rng, rng};

/// Transitions in network units: encoded states, grid action indices, mask = 1 − terminal.
#[derive(Debug, Clone, Default)]
pub struct Transitions {
    pub input: usize,
    pub s: Vec<f32>,
    pub s2: Vec<f32>,
    pub a: Vec<u32>,
    pub mask: Vec<f32>,
    /// Indices of episode starts (the values are read there).
    pub initial: Vec<usize>,
}

impl Transitions {
    pub fn len(&self) -> usize {
        self.a.len()
    }

    pub fn is_empty(&self) -> bool {
        self.a.is_empty()
    }
}

#[derive(Debug, Clone, Copy)]
pub struct FitConfig {
    pub batch_size: usize,
    pub gamma: f64,
    pub rounds: u64,
    pub steps_per_round: u64,
    pub lr: f64,
}

/// Shape of a Q network: `input → hidden (× layers) → heads · actions`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub input: usize,
    pub hidden: usize,
    pub layers: usize,
    pub actions: usize,
    pub heads: usize,
}

impl Shape {
    /// A burn module of this shape (initial weights from `seed`), the template of records.
    pub fn module(&self, seed: u64, device: &burn::tensor::Device) -> Mlp {
        Mlp::new(
            self.input,
            self.hidden,
            self.layers,
            self.heads * self.actions,
            Activation::Relu,
            &mut rng(seed),
            device,
        )
    }
}

/// A Q network as flat parameters.
#[derive(Debug, Clone)]
pub struct QNet {
    pub shape: Shape,
    layout: MlpLayout,
    pub params: Vec<f32>,
}

/// Rows per inference chunk over the whole dataset.
const CHUNK: usize = 4096;

impl QNet {
    pub fn new(shape: Shape, params: Vec<f32>) -> Result<Self, LayoutError> {
        let mut dims = vec![shape.input];
        dims.extend(std::iter::repeat_n(shape.hidden, shape.layers));
        dims.push(shape.heads * shape.actions);
        let (mut at, mut sizes) = (0, Vec::new());
        let layout = MlpLayout::new(&dims, false, &mut at, &mut sizes);
        if at != params.len() {
            return Err(LayoutError::ParamCount {
                got: params.len(),
                expected: at,
            });
        }
        Ok(Self { shape, layout, params })
    }

    /// Freshly initialized (PyTorch's default init, from `seed`).
    pub fn fresh(shape: Shape, seed: u64, device: &burn::tensor::Device) -> Result<Self, LayoutError> {
        let (params, _) = flatten(&shape.module(seed, device));
        Self::new(shape, params)
    }

    /// The network as a burn module (for records).
    pub fn to_module(&self, device: &burn::tensor::Device) -> Result<Mlp, LayoutError> {
        unflatten(self.shape.module(0, device), &self.params)
    }

    /// Outputs for `rows` inputs, [rows × heads·actions].
    pub fn infer(&self, x: &[f32], rows: usize, w: &mut MlpWork) -> Vec<f32> {
        let (inp, out) = (self.shape.input, self.shape.heads * self.shape.actions);
        let mut all = Vec::with_capacity(rows * out);
        for start in (0..rows).step_by(CHUNK) {
            let n = CHUNK.min(rows - start);
            self.layout
                .infer(&self.params, w, &x[start * inp..(start + n) * inp], n, 1);
            all.extend_from_slice(&w.out[..n * out]);
        }
        all
    }

    /// argmax_a of head 0 for each of `rows` inputs among the `allowed` actions ([rows ×
    /// actions]; `None` = all; ties: the lowest index).
    pub fn greedy(&self, x: &[f32], rows: usize, allowed: Option<&[bool]>, w: &mut MlpWork) -> Vec<u32> {
        let q = self.infer(x, rows, w);
        let (na, width) = (self.shape.actions, self.shape.heads * self.shape.actions);
        (0..rows)
            .map(|i| {
                let row = &q[i * width..i * width + na];
                match allowed {
                    None => argmax(row) as u32,
                    Some(m) => argmax_allowed(row, &m[i * na..(i + 1) * na]) as u32,
                }
            })
            .collect()
    }
}

/// Index of the largest value; ties go to the first (0 when empty).
pub fn argmax<T: PartialOrd>(v: &[T]) -> usize {
    v.iter().enumerate().fold(0, |b, (i, x)| if *x > v[b] { i } else { b })
}

/// argmax over the entries whose `allowed` flag is set (the first entry when none is).
pub fn argmax_allowed(v: &[f32], allowed: &[bool]) -> usize {
    let mut best: Option<usize> = None;
    for (i, (x, ok)) in v.iter().zip(allowed).enumerate() {
        if *ok && best.is_none_or(|b| *x > v[b]) {
            best = Some(i);
        }
    }
    best.unwrap_or(0)
}

/// The actions of each row whose behaviour probability is at least `tau` times the row's
/// largest (discrete BCQ's support rule), from a classifier's logits [rows × actions].
pub fn support_of(logits: &[f32], actions: usize, tau: f64) -> Vec<bool> {
    let mut out = Vec::with_capacity(logits.len());
    for row in logits.chunks_exact(actions) {
        let m = row.iter().fold(f32::NEG_INFINITY, |a, b| a.max(*b));
        // p_a / p_max = exp(l_a − l_max).
        out.extend(row.iter().map(|l| f64::from(l - m).exp() >= tau));
    }
    out
}

/// Minibatch Adam on one network for one fit: optimizer state, the batch generator and
/// reused buffers.
struct Sgd {
    g: Rng,
    adam: Adam,
    grad: Vec<f32>,
    work: MlpWork,
    xb: Vec<f32>,
    idx: Vec<usize>,
    dout: Vec<f32>,
}

impl Sgd {
    fn new(net: &QNet, seed: u64) -> Self {
        Self {
            g: rng(seed),
            adam: Adam::new(net.params.len()),
            grad: vec![0.0; net.params.len()],
            work: MlpWork::default(),
            xb: Vec::new(),
            idx: Vec::new(),
            dout: Vec::new(),
        }
    }

    /// `steps` Adam steps on batches of `b` transitions drawn uniformly from `t`;
    /// `dout_of(outputs, batch indices, dout)` writes ∂loss/∂outputs into the zeroed `dout`.
    #[allow(clippy::too_many_arguments)]
    fn steps(
        &mut self,
        net: &mut QNet,
        t: &Transitions,
        b: usize,
        steps: u64,
        lr: f64,
        stop: &dyn Fn() -> Option<Stop>,
        mut dout_of: impl FnMut(&[f32], &[usize], &mut [f32]),
    ) -> Result<(), Stop> {
        let (inp, width) = (net.shape.input, net.shape.heads * net.shape.actions);
        self.dout.resize(b * width, 0.0);
        for _ in 0..steps {
            if let Some(s) = stop() {
                return Err(s);
            }
            self.xb.clear();
            self.idx.clear();
            for _ in 0..b {
                let i = self.g.random_range(0..t.len());
                self.xb.extend_from_slice(&t.s[i * inp..(i + 1) * inp]);
                self.idx.push(i);
            }
            net.layout.forward(&net.params, &mut self.work, &self.xb, b, 1);
            self.dout.iter_mut().for_each(|d| *d = 0.0);
            dout_of(&self.work.out, &self.idx, &mut self.dout);
            self.grad.iter_mut().for_each(|v| *v = 0.0);
            net.layout
                .backward(&net.params, &mut self.grad, &mut self.work, &self.dout, None, 1);
            self.adam.step(&mut net.params, &self.grad, lr);
        }
        Ok(())
    }
}

/// Fits a behaviour classifier (logits over the grid actions) to the data's actions by
/// softmax cross-entropy: `steps` Adam steps on minibatches.
pub fn fit_classifier(
    net: &mut QNet,
    t: &Transitions,
    c: &FitConfig,
    steps: u64,
    seed: u64,
    stop: &dyn Fn() -> Option<Stop>,
) -> Result<(), Stop> {
    let na = net.shape.actions;
    let b = c.batch_size;
    let mut sgd = Sgd::new(net, seed);
    sgd.steps(net, t, b, steps, c.lr, stop, |out, idx, dout| {
        // d/dlogits of the mean cross-entropy: (softmax − onehot) / B.
        for (k, &i) in idx.iter().enumerate() {
            let row = &out[k * na..(k + 1) * na];
            let m = row.iter().fold(f32::NEG_INFINITY, |a, x| a.max(*x));
            let z: f32 = row.iter().map(|l| (l - m).exp()).sum();
            for j in 0..na {
                let p = (row[j] - m).exp() / z;
                dout[k * na + j] = (p - if j == t.a[i] as usize { 1.0 } else { 0.0 }) / b as f32;
            }
        }
    })
}

/// How a target picks a' at s'.
pub enum Next<'a> {
    /// FQI: the greedy action of each head among the actions `allowed` at each s'
    /// ([rows × actions]; `None` = all).
    Max(Option<&'a [bool]>),
    /// FQE: the evaluated policy's action at every s'.
    Policy(&'a [u32]),
}

/// Fits `net` (one head per entry of `rewards`, each a per-transition reward) by fitted
/// iteration. Deterministic given `seed`; `stop` is polled every step.
pub fn fit(
    net: &mut QNet,
    t: &Transitions,
    rewards: &[&[f32]],
    next: Next<'_>,
    c: &FitConfig,
    seed: u64,
    stop: &dyn Fn() -> Option<Stop>,
) -> Result<(), Stop> {
    let (na, heads) = (net.shape.actions, net.shape.heads);
    let width = na * heads;
    let n = t.len();
    debug_assert_eq!(rewards.len(), heads);
    let gamma = c.gamma as f32;
    let mut sgd = Sgd::new(net, seed);
    let mut y = vec![0.0f32; n * heads];
    let b = c.batch_size;
    for _ in 0..c.rounds {
        let q2 = net.infer(&t.s2, n, &mut sgd.work);
        for i in 0..n {
            let row = &q2[i * width..(i + 1) * width];
            for (h, r) in rewards.iter().enumerate() {
                let block = &row[h * na..(h + 1) * na];
                let v = match next {
                    Next::Max(None) => block[argmax(block)],
                    Next::Max(Some(allowed)) => block[argmax_allowed(block, &allowed[i * na..(i + 1) * na])],
                    Next::Policy(pi) => block[pi[i] as usize],
                };
                y[i * heads + h] = (1.0 - gamma) * r[i] + gamma * t.mask[i] * v;
            }
        }
        // d/dQ of the mean over the batch and heads of (Q − y)², at the taken actions.
        let scale = 2.0 / (b * heads) as f32;
        sgd.steps(net, t, b, c.steps_per_round, c.lr, stop, |out, idx, dout| {
            for (k, &i) in idx.iter().enumerate() {
                for h in 0..heads {
                    let col = k * width + h * na + t.a[i] as usize;
                    dout[col] = scale * (out[col] - y[i * heads + h]);
                }
            }
        })?;
    }
    Ok(())
}

/// The mean over episode starts of each head's Q at the policy's action there: the
/// (1−γ)-normalized discounted return per head (in the rewards' units). `allowed` is the
/// support at every transition's s ([len × actions]), as the policy acts under it.
pub fn initial_values(net: &QNet, t: &Transitions, policy: &QNet, allowed: Option<&[bool]>) -> Vec<f64> {
    let mut w = MlpWork::default();
    let inp = t.input;
    let na = policy.shape.actions;
    let x0: Vec<f32> = t
        .initial
        .iter()
        .flat_map(|&i| t.s[i * inp..(i + 1) * inp].to_vec())
        .collect();
    let m0: Option<Vec<bool>> = allowed.map(|m| {
        t.initial
            .iter()
            .flat_map(|&i| m[i * na..(i + 1) * na].to_vec())
            .collect()
    });
    let rows = t.initial.len();
    let a0 = policy.greedy(&x0, rows, m0.as_deref(), &mut w);
    let q = net.infer(&x0, rows, &mut w);
    let (na, heads) = (net.shape.actions, net.shape.heads);
    let mut out = vec![0.0f64; heads];
    for (k, a) in a0.iter().enumerate() {
        for (h, o) in out.iter_mut().enumerate() {
            *o += f64::from(q[k * na * heads + h * na + *a as usize]) / rows.max(1) as f64;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-state chain with two actions: in state 0, action 1 pays 1 and moves to state 1,
    /// action 0 pays 0 and stays; state 1 always pays 0.5 and stays. One-hot inputs.
    fn chain() -> (Transitions, Vec<f32>) {
        let mut t = Transitions {
            input: 2,
            ..Default::default()
        };
        let mut r = Vec::new();
        let onehot = |s: usize| if s == 0 { [1.0, 0.0] } else { [0.0, 1.0] };
        for (s, a, rew, s2) in [(0, 0, 0.0, 0), (0, 1, 1.0, 1), (1, 0, 0.5, 1), (1, 1, 0.5, 1)] {
            t.s.extend(onehot(s));
            t.s2.extend(onehot(s2));
            t.a.push(a);
            t.mask.push(1.0);
            r.push(rew);
        }
        t.initial = vec![0, 2]; // transitions 0 and 2 start in states 0 and 1
        (t, r)
    }

    fn cfg(rounds: u64) -> FitConfig {
        FitConfig {
            batch_size: 32,
            gamma: 0.9,
            rounds,
            steps_per_round: 200,
            lr: 3e-3,
        }
    }

    #[test]
    fn fqi_finds_the_optimal_values_of_a_chain_and_fqe_evaluates_a_fixed_policy() {
        let (t, r) = chain();
        let shape = Shape {
            input: 2,
            hidden: 16,
            layers: 2,
            actions: 2,
            heads: 1,
        };
        let dev = burn::tensor::Device::flex();
        let mut q = QNet::fresh(shape, 1, &dev).unwrap();
        fit(&mut q, &t, &[&r], Next::Max(None), &cfg(80), 2, &|| None).unwrap();
        // Normalized optimal values: V(1) = 0.5; Q(0,1) = 0.1·1 + 0.9·0.5 = 0.55;
        // Q(0,0) = 0.9·V(0) = 0.9·0.55 = 0.495 → greedy action 1 in state 0.
        let mut w = MlpWork::default();
        let v = q.infer(&t.s[..2], 1, &mut w);
        assert!((v[1] - 0.55).abs() < 0.02, "Q(0,1) = {}", v[1]);
        assert!((v[0] - 0.495).abs() < 0.02, "Q(0,0) = {}", v[0]);
        // Rows 0 and 1 are state 0 (state 1's two actions tie).
        assert_eq!(q.greedy(&t.s[..4], 2, None, &mut w), vec![1, 1]);

        // FQE of "always action 0" on two heads (reward, and a cost of 1 for action 1 only):
        // in state 0 the policy stays forever → reward 0, cost 0; from state 1 → 0.5, 0.
        let stay = vec![0u32; 4];
        let cost: Vec<f32> = t.a.iter().map(|a| *a as f32).collect();
        let two = Shape { heads: 2, ..shape };
        let mut e = QNet::fresh(two, 3, &dev).unwrap();
        fit(&mut e, &t, &[&r, &cost], Next::Policy(&stay), &cfg(80), 4, &|| None).unwrap();
        let mut policy = QNet::fresh(shape, 5, &dev).unwrap();
        // A policy net that prefers action 0 everywhere: zero weights, bias favouring output 0.
        policy.params.iter_mut().for_each(|p| *p = 0.0);
        let last_bias = policy.params.len() - 2;
        policy.params[last_bias] = 1.0;
        let vals = initial_values(&e, &t, &policy, None);
        // Initial states 0 and 1 → mean of (0, 0.5) = 0.25 reward; cost 0.
        assert!((vals[0] - 0.25).abs() < 0.02, "reward value {vals:?}");
        assert!(vals[1].abs() < 0.02, "cost value {vals:?}");
    }

    #[test]
    fn the_classifier_learns_the_behaviour_and_the_support_drops_unseen_actions() {
        // State 0 always takes action 1, state 1 takes both equally often.
        let (mut t, _) = chain();
        t.a = vec![1, 1, 0, 1];
        let shape = Shape {
            input: 2,
            hidden: 16,
            layers: 1,
            actions: 2,
            heads: 1,
        };
        let dev = burn::tensor::Device::flex();
        let mut b = QNet::fresh(shape, 1, &dev).unwrap();
        fit_classifier(&mut b, &t, &cfg(1), 1500, 3, &|| None).unwrap();
        let mut w = MlpWork::default();
        let logits = b.infer(&t.s, 4, &mut w);
        let p1 = |row: usize| {
            let l = &logits[row * 2..row * 2 + 2];
            (l[1].exp() / (l[0].exp() + l[1].exp())) as f64
        };
        assert!(p1(0) > 0.95, "state 0 takes action 1: {}", p1(0));
        assert!((p1(2) - 0.5).abs() < 0.1, "state 1 takes both: {}", p1(2));
        let allowed = support_of(&logits, 2, 0.3);
        assert_eq!(allowed, vec![false, true, false, true, true, true, true, true]);
        // The greedy choice respects the support even where Q prefers an unseen action.
        assert_eq!(argmax_allowed(&[5.0, 1.0], &[false, true]), 1);
        assert_eq!(argmax_allowed(&[5.0, 1.0], &[false, false]), 0);
    }

    #[test]
    fn a_fit_is_reproducible_from_its_seed_and_stops_when_asked() {
        let (t, r) = chain();
        let shape = Shape {
            input: 2,
            hidden: 8,
            layers: 1,
            actions: 2,
            heads: 1,
        };
        let dev = burn::tensor::Device::flex();
        let run = |seed| {
            let mut q = QNet::fresh(shape, 1, &dev).unwrap();
            fit(&mut q, &t, &[&r], Next::Max(None), &cfg(3), seed, &|| None).unwrap();
            q.params
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
        let mut q = QNet::fresh(shape, 1, &dev).unwrap();
        let stopped = fit(&mut q, &t, &[&r], Next::Max(None), &cfg(3), 1, &|| {
            Some(Stop::Cancelled)
        });
        assert!(stopped.is_err());
        // The module round trip keeps every parameter.
        let m = q.to_module(&dev).unwrap();
        assert_eq!(flatten(&m).0, q.params);
    }
}
