//! The inference runtime: a policy artifact loaded onto a plain (non-autodiff) device, with
//! one `act` for every algorithm. The serving layer and evaluation both call this, so an
//! evaluation runs exactly the served code.

use std::path::Path;

use burn::tensor::Device;
use serde_json::Value;

use super::artifact::{self, Manifest};
use crate::algo::baselines::bc::Encoding;
use crate::algo::baselines::fqi::argmax;
use crate::algo::copo::neural::{MAX_COMPONENTS, actor_outputs, component_log_densities};
use crate::algo::fisor::FisorRuntime;
use crate::algo::nn::frozen::Engine;
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::nn::{host, tensor2};
use crate::algo::sdqc::SdqcRuntime;
use crate::algo::sdqc::gate::{Branch, Gate};
use crate::dataset::Space;
use crate::env::eval::{Act, Policy};
use crate::policy::q_mixture::{QMixtureRuntime, record};
use crate::rng::rng;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Artifact(#[from] artifact::ArtifactError),
    #[error("policy {id}: {problem}")]
    Load { id: String, problem: String },
    #[error("observation: {0}")]
    Observation(String),
}

/// An MLP policy: behaviour cloning (deterministic), or a Gaussian actor (neural COPO) whose
/// network emits [μ, raw log σ] — or a mixture of K such components behind K logits — and which
/// is served as tanh(μ) or clip(μ) (deterministic mode; a mixture's densest component's μ)
/// or sampled with the call's seed (stochastic mode).
pub struct BcRuntime {
    device: Device,
    net: Mlp,
    encoding: Encoding,
    gaussian: Option<Gaussian>,
    /// A mixture actor's cost gate: η_g and Q̂_c(s, a) (`copo::episodes::fit_cost_gate`).
    cost_gate: Option<(f64, Mlp)>,
}

#[derive(Debug, Clone, Copy)]
struct Gaussian {
    stochastic: bool,
    log_std_min: f32,
    log_std_max: f32,
    /// u → the box by clipping (a clipped-Gaussian actor) instead of tanh.
    clip: bool,
    /// Mixture components (1 = one Gaussian; see `copo::neural::actor_outputs` for the layout).
    components: usize,
}

impl Gaussian {
    /// The (μ, raw log σ) the action is drawn from: the one Gaussian's, or a mixture's
    /// component — in deterministic mode the one whose mean the mixture makes most likely (the
    /// behaviour the data weights most at this state, where the mixture's mean would average
    /// opposite ones), in stochastic mode one drawn by its probability.
    ///
    /// With a cost gate (`costs` = η_g·Q̂_c(s, a_j) per component) the deterministic mode takes
    /// the component of the largest log density minus its cost, and the stochastic mode draws
    /// component j with probability ∝ w_j·exp(−η_g·Q̂_c(s, a_j)): the mixture tilted by the
    /// cost the data's behaviour met after that action.
    fn component<'a>(
        &self,
        v: &'a [f32],
        ad: usize,
        costs: Option<&[f64]>,
        g: &mut crate::rng::Rng,
    ) -> (&'a [f32], &'a [f32]) {
        let k = self.components;
        if k <= 1 {
            return (&v[..ad], &v[ad..2 * ad]);
        }
        let cost = |j: usize| costs.map_or(0.0, |c| c[j]);
        let pick = if self.stochastic {
            use rand::RngExt;
            let logits: Vec<f64> = (0..k).map(|j| f64::from(v[j]) - cost(j)).collect();
            let top = logits.iter().fold(f64::NEG_INFINITY, |m, x| m.max(*x));
            let p: Vec<f64> = logits.iter().map(|x| (x - top).exp()).collect();
            draw_index(&p, g.random::<f64>() * p.iter().sum::<f64>())
        } else {
            let dens = component_log_densities(v, ad, k, self.log_std_min, self.log_std_max);
            argmax(&dens.iter().enumerate().map(|(j, d)| d - cost(j)).collect::<Vec<_>>())
        };
        (
            &v[k + pick * ad..k + (pick + 1) * ad],
            &v[k + (k + pick) * ad..k + (k + pick + 1) * ad],
        )
    }
}

impl BcRuntime {
    fn load(m: &Manifest, files: &[(String, Vec<u8>)], device: &Device) -> Result<Self, String> {
        Self::from_serving(&m.serving, files, device)
    }

    /// The runtime of an artifact's serving block and weight files (before it is written: the
    /// trainer evaluates the policy it is about to hand over).
    pub fn from_serving(serving: &Value, files: &[(String, Vec<u8>)], device: &Device) -> Result<Self, String> {
        let encoding: Encoding = serde_json::from_value(serving["encoding"].clone()).map_err(|e| e.to_string())?;
        let net = &serving["network"];
        let get = |k: &str| {
            net[k]
                .as_u64()
                .map(|v| v as usize)
                .ok_or(format!("serving.network.{k} missing"))
        };
        let act: Activation = serde_json::from_value(net["activation"].clone()).map_err(|e| e.to_string())?;
        let gaussian = match &net["gaussian"] {
            Value::Null => None,
            g => Some(Gaussian {
                stochastic: match g["mode"].as_str() {
                    Some("stochastic") => true,
                    Some("deterministic") => false,
                    other => {
                        return Err(format!(
                            "serving.network.gaussian.mode: {other:?} is not stochastic|deterministic"
                        ));
                    }
                },
                log_std_min: g["log_std_min"]
                    .as_f64()
                    .ok_or("serving.network.gaussian.log_std_min missing")? as f32,
                log_std_max: g["log_std_max"]
                    .as_f64()
                    .ok_or("serving.network.gaussian.log_std_max missing")? as f32,
                // Absent in artifacts from before the clipped Gaussian: tanh.
                clip: match g["squash"].as_str() {
                    None | Some("tanh") => false,
                    Some("clip") => true,
                    Some(other) => return Err(format!("serving.network.gaussian.squash: {other:?} is not tanh|clip")),
                },
                // Absent in artifacts from before mixture actors: one Gaussian.
                components: match g["components"].as_u64() {
                    None => 1,
                    Some(k) if (1..=MAX_COMPONENTS as u64).contains(&k) => k as usize,
                    Some(k) => {
                        return Err(format!(
                            "serving.network.gaussian.components: {k} is outside 1..={MAX_COMPONENTS}"
                        ));
                    }
                },
            }),
        };
        if gaussian.is_some() && !matches!(encoding.action_space, Space::Box { .. }) {
            return Err("a Gaussian actor needs a box action space".into());
        }
        let outputs = match gaussian {
            Some(gs) => actor_outputs(encoding.output_dim(), gs.components),
            None => encoding.output_dim(),
        };
        let mlp = Mlp::new(
            encoding.input_dim(),
            get("hidden")?,
            get("layers")?,
            outputs,
            act,
            &mut rng(0),
            device,
        );
        let cost_gate = match &serving["cost_gate"] {
            Value::Null => None,
            cg => {
                if gaussian.is_none_or(|g| g.components <= 1) {
                    return Err("serving.cost_gate needs a mixture actor (gaussian.components >= 2)".into());
                }
                let field = |k: &str| cg[k].as_u64().ok_or(format!("serving.cost_gate.{k} missing"));
                let q = Mlp::new(
                    encoding.input_dim() + encoding.output_dim(),
                    field("hidden")? as usize,
                    field("layers")? as usize,
                    1,
                    Activation::Relu,
                    &mut rng(0),
                    device,
                );
                let eta = cg["eta"]
                    .as_f64()
                    .filter(|e| e.is_finite() && *e >= 0.0)
                    .ok_or("serving.cost_gate.eta must be a number >= 0")?;
                Some((eta, record(files, "cost_q.bpk", q)?))
            }
        };
        Ok(Self {
            cost_gate,
            device: device.clone(),
            net: record(files, "policy.bpk", mlp)?,
            encoding,
            gaussian,
        })
    }

    /// Whether `act` samples (a stochastic Gaussian actor) rather than returning one action
    /// per observation.
    pub fn is_stochastic(&self) -> bool {
        self.gaussian.is_some_and(|g| g.stochastic)
    }

    pub fn act(&self, obs: &[f32], g: &mut crate::rng::Rng) -> Vec<f32> {
        let mut x = Vec::new();
        self.encoding.encode(obs, &mut x);
        let mut out = self
            .net
            .forward(tensor2(x.clone(), [1, self.encoding.input_dim()], &self.device));
        if let Some(gs) = self.gaussian {
            // u = μ (+ σ·ε when stochastic); tanh(u), or clip(u), is mapped into the action box.
            let ad = self.encoding.output_dim();
            let v = host(out);
            let costs = self.cost_gate.as_ref().map(|(eta, q)| {
                // Q̂_c at each component's served action, in the network's unit box.
                let k = gs.components;
                let mut xs = Vec::with_capacity(k * (x.len() + ad));
                for j in 0..k {
                    xs.extend_from_slice(&x);
                    xs.extend(
                        v[k + j * ad..k + (j + 1) * ad]
                            .iter()
                            .map(|m| if gs.clip { m.clamp(-1.0, 1.0) } else { m.tanh() }),
                    );
                }
                let qs = host(q.forward(tensor2(xs, [k, x.len() + ad], &self.device)));
                qs.iter().map(|q| eta * f64::from(*q)).collect::<Vec<f64>>()
            });
            let (mu, raw) = gs.component(&v, ad, costs.as_deref(), g);
            let eps = if gs.stochastic {
                crate::algo::nn::normal(ad, g)
            } else {
                vec![0.0; ad]
            };
            let u: Vec<f32> = (0..ad)
                .map(|k| {
                    let log_std = gs.log_std_min + 0.5 * (gs.log_std_max - gs.log_std_min) * (raw[k].tanh() + 1.0);
                    mu[k] + log_std.exp() * eps[k]
                })
                .collect();
            if gs.clip {
                return self.encoding.from_unit_box(&u);
            }
            out = tensor2(u, [1, ad], &self.device);
        }
        match self.encoding.action_space {
            Space::Discrete { .. } => {
                let v = host(out);
                vec![crate::algo::fisor::argmin(&v.iter().map(|x| -x).collect::<Vec<_>>()) as f32]
            }
            Space::Box { .. } => host(self.encoding.squash(out)),
        }
    }
}

/// The first index whose cumulative weight exceeds `x` (x in [0, Σ weights)); the last one when
/// rounding leaves x at or past the total.
fn draw_index(weights: &[f64], x: f64) -> usize {
    let mut acc = 0.0;
    for (i, w) in weights.iter().enumerate() {
        acc += w;
        if x < acc {
            return i;
        }
    }
    weights.len().saturating_sub(1)
}

/// A tabular policy π(a|s) (COPO, BPLC on discrete datasets): sampled with the call's seed, or
/// its argmax in deterministic mode.
pub struct TabularRuntime {
    actions: usize,
    policy: Vec<f64>,
    deterministic: bool,
}

impl TabularRuntime {
    fn load(m: &Manifest, files: &[(String, Vec<u8>)]) -> Result<Self, String> {
        let t = &m.serving["tabular"];
        let states = t["states"].as_u64().ok_or("serving.tabular.states missing")? as usize;
        let actions = t["actions"].as_u64().ok_or("serving.tabular.actions missing")? as usize;
        let bytes = files
            .iter()
            .find(|f| f.0 == "policy.json")
            .map(|f| &f.1)
            .ok_or("missing policy.json")?;
        let policy: Vec<f64> = serde_json::from_slice(bytes).map_err(|e| format!("policy.json: {e}"))?;
        if policy.len() != states * actions || actions == 0 {
            return Err(format!(
                "policy.json has {} entries, expected {states} states × {actions} actions",
                policy.len()
            ));
        }
        Ok(Self {
            actions,
            policy,
            deterministic: t["mode"] == "deterministic",
        })
    }

    pub fn act(&self, obs: &[f32], g: &mut crate::rng::Rng) -> Vec<f32> {
        use rand::RngExt;
        let s = obs.first().map_or(0, |v| v.max(0.0) as usize);
        let row = self.policy.get(s * self.actions..(s + 1) * self.actions).unwrap_or(&[]);
        let pick = if self.deterministic {
            row.iter()
                .enumerate()
                .fold(0, |b, (a, p)| if *p > row[b] { a } else { b })
        } else {
            draw_index(row, g.random())
        };
        vec![pick as f32]
    }
}

/// A loaded policy of any algorithm.
pub enum Runtime {
    Tabular(Box<TabularRuntime>),
    Bc(Box<BcRuntime>),
    Fisor(Box<FisorRuntime>),
    Sdqc(Box<SdqcRuntime>),
    QMixture(Box<QMixtureRuntime>),
}

/// Per-call options.
#[derive(Debug, Clone, Copy, Default)]
pub struct ActOptions {
    /// Seed of the call's sampling; drawn by the caller when absent.
    pub seed: u64,
    /// Candidates for FISOR/SDQC (default: the artifact's, 16).
    pub candidates: Option<usize>,
    pub gate: Gate,
    pub return_candidates: bool,
}

/// One decision. Fields an algorithm does not compute are `None`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActOutput {
    pub action: Vec<f32>,
    pub branch: Option<Branch>,
    pub v_h_low: Option<f32>,
    pub v_h_up: Option<f32>,
    pub q_h: Option<f32>,
    pub seed: u64,
    pub candidates: Option<Vec<(Vec<f32>, f32)>>,
}

impl ActOutput {
    /// A decision with no safety values (BC, COPO, BPLC).
    fn action_only(action: Vec<f32>, seed: u64) -> Self {
        Self {
            action,
            branch: None,
            v_h_low: None,
            v_h_up: None,
            q_h: None,
            seed,
            candidates: None,
        }
    }
}

pub struct LoadedPolicy {
    pub manifest: Manifest,
    pub runtime: Runtime,
}

impl LoadedPolicy {
    /// Loads and verifies an artifact directory.
    pub fn load_dir(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        let (manifest, files) = artifact::read_dir(dir)?;
        let load_err = |problem: String| PolicyError::Load {
            id: manifest.id.clone(),
            problem,
        };
        let runtime = match manifest.algorithm.as_str() {
            "bc-all" | "bc-safe" => {
                Runtime::Bc(Box::new(BcRuntime::load(&manifest, &files, device).map_err(load_err)?))
            }
            "bplc" if manifest.serving.get("q_mixture").is_some() => Runtime::QMixture(Box::new(
                QMixtureRuntime::load(&manifest, &files, device).map_err(load_err)?,
            )),
            "copo" | "bplc" if manifest.serving.get("tabular").is_some() => {
                Runtime::Tabular(Box::new(TabularRuntime::load(&manifest, &files).map_err(load_err)?))
            }
            // Neural COPO: a tanh-Gaussian actor served like a BC network.
            "copo" => Runtime::Bc(Box::new(BcRuntime::load(&manifest, &files, device).map_err(load_err)?)),
            "fisor" => Runtime::Fisor(Box::new(
                FisorRuntime::load(&manifest.serving, &files, device).map_err(load_err)?,
            )),
            "sdqc" => Runtime::Sdqc(Box::new(
                SdqcRuntime::load(&manifest.serving, &files, device).map_err(load_err)?,
            )),
            other => return Err(load_err(format!("algorithm `{other}` cannot be served"))),
        };
        Ok(Self { manifest, runtime })
    }

    /// Selects the engine of the diffusion policies (FISOR, SDQC); others have one.
    pub fn with_engine(mut self, engine: Engine) -> Self {
        match &mut self.runtime {
            Runtime::Fisor(f) => f.engine = engine,
            Runtime::Sdqc(s) => s.engine = engine,
            Runtime::Bc(_) | Runtime::Tabular(_) | Runtime::QMixture(_) => {}
        }
        self
    }

    /// An SDQC policy's rule for choosing among its candidates (others: none).
    pub fn safe_choice(&self) -> Option<crate::algo::sdqc::gate::SafeChoice> {
        match &self.runtime {
            Runtime::Sdqc(s) => Some(s.safe_choice()),
            _ => None,
        }
    }

    /// Overrides an SDQC policy's rule for choosing among its candidates (others: no-op).
    pub fn with_safe_choice(mut self, c: crate::algo::sdqc::gate::SafeChoice) -> Self {
        if let Runtime::Sdqc(s) = &mut self.runtime {
            s.set_safe_choice(c);
        }
        self
    }

    /// Whether this is an SDQC policy (the runtime with a gate).
    pub fn is_sdqc(&self) -> bool {
        matches!(self.runtime, Runtime::Sdqc(_))
    }

    /// Threads the fast engine may split one FISOR/SDQC action's candidates across (policies
    /// with ≥ 2^20 ε-network weights only; 1 = never).
    pub fn with_candidate_threads(mut self, threads: usize) -> Self {
        match &mut self.runtime {
            Runtime::Fisor(f) => f.candidate_threads = threads.max(1),
            Runtime::Sdqc(s) => s.candidate_threads = threads.max(1),
            Runtime::Bc(_) | Runtime::Tabular(_) | Runtime::QMixture(_) => {}
        }
        self
    }

    /// Whether the call's seed selects the policy for a whole episode (a mixture served at the
    /// trajectory level): callers keep one seed per episode for such policies.
    pub fn seed_per_episode(&self) -> bool {
        matches!(&self.runtime, Runtime::QMixture(q) if !q.is_deterministic())
    }

    /// Checks an observation against the policy's observation space.
    pub fn validate(&self, obs: &[f32]) -> Result<(), PolicyError> {
        self.manifest
            .observation_space
            .check_value(obs)
            .map_err(PolicyError::Observation)
    }

    /// One decision for a validated observation.
    pub fn act(&self, obs: &[f32], o: &ActOptions) -> ActOutput {
        let mut g = rng(o.seed);
        match &self.runtime {
            Runtime::Bc(b) => ActOutput::action_only(b.act(obs, &mut g), o.seed),
            Runtime::QMixture(q) => ActOutput::action_only(q.act(obs, o.seed), o.seed),
            Runtime::Tabular(t) => ActOutput::action_only(t.act(obs, &mut g), o.seed),
            Runtime::Fisor(f) => {
                let d = f.deploy(obs, o.candidates.unwrap_or(f.candidates), &mut g);
                ActOutput {
                    action: d.action,
                    branch: None,
                    v_h_low: None,
                    v_h_up: None,
                    q_h: Some(d.q_h),
                    seed: o.seed,
                    candidates: o.return_candidates.then_some(d.candidates),
                }
            }
            Runtime::Sdqc(s) => {
                let d = s.deploy(obs, o.candidates.unwrap_or(s.candidates), o.gate, &mut g);
                ActOutput {
                    action: d.action,
                    branch: Some(d.branch),
                    v_h_low: Some(d.v_low),
                    v_h_up: Some(d.v_up),
                    q_h: Some(d.q_h),
                    seed: o.seed,
                    candidates: o.return_candidates.then_some(d.candidates),
                }
            }
        }
    }
}

/// A served policy as an evaluation `Policy`: each step is one `act` call, seeded from the
/// episode's generator, through exactly the served code path. Policies whose seed selects a
/// mixture member ([`LoadedPolicy::seed_per_episode`]) keep one seed for the whole episode.
pub struct Served<'a> {
    pub policy: &'a LoadedPolicy,
    pub options: ActOptions,
    episode_seed: Option<u64>,
}

impl<'a> Served<'a> {
    pub fn new(policy: &'a LoadedPolicy, options: ActOptions) -> Self {
        Self {
            policy,
            options,
            episode_seed: None,
        }
    }

    /// One full decision, its sampling seed drawn from the episode's generator.
    pub fn decide(&mut self, observation: &[f32], rng: &mut crate::rng::Rng) -> ActOutput {
        use rand::RngExt;
        let seed = if self.policy.seed_per_episode() {
            *self.episode_seed.get_or_insert_with(|| rng.random())
        } else {
            rng.random()
        };
        let o = ActOptions { seed, ..self.options };
        self.policy.act(observation, &o)
    }
}

impl Policy for Served<'_> {
    fn act(&mut self, observation: &[f32], rng: &mut crate::rng::Rng) -> Act {
        let out = self.decide(observation, rng);
        Act {
            action: out.action,
            branch: out.branch.map(|b| b.as_str().to_string()),
        }
    }

    fn begin_episode(&mut self) {
        self.episode_seed = None;
    }
}
