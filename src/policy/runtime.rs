//! The inference runtime: a policy artifact loaded onto a plain (non-autodiff) device, with
//! one `act` for every algorithm. The serving layer and evaluation both call this, so an
//! evaluation runs exactly the served code.

use std::path::Path;

use burn::tensor::Device;
use serde_json::Value;

use super::artifact::{self, Manifest};
use crate::algo::artifact::ArtifactError;
pub use crate::algo::baselines::mlp_policy::BcRuntime;
use crate::algo::baselines::mlp_policy::draw_index;
use crate::algo::copo::serving::{PolicyMode, TABLE_FILE, TabularServing, TabularSpec};
use crate::algo::fisor::FisorRuntime;
use crate::algo::nn::frozen::Engine;
use crate::algo::sdqc::SdqcRuntime;
use crate::algo::sdqc::gate::{Branch, Gate};
use crate::env::eval::{Act, Policy};
use crate::policy::q_mixture::QMixtureRuntime;
use crate::rng::rng;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Artifact(#[from] artifact::ArtifactError),
    /// The manifest's serving block or a weight file does not make the algorithm's runtime.
    #[error("policy {id}: {source}")]
    Load {
        id: String,
        #[source]
        source: ArtifactError,
    },
    #[error("policy {id}: algorithm `{algorithm}` cannot be served")]
    Unservable { id: String, algorithm: String },
    #[error("observation: {0}")]
    Observation(String),
}

/// A tabular policy π(a|s) (COPO, BPLC on discrete datasets): sampled with the call's seed, or
/// its argmax in deterministic mode.
pub struct TabularRuntime {
    actions: usize,
    policy: Vec<f64>,
    deterministic: bool,
}

impl TabularRuntime {
    fn load(serving: &Value, files: &[(String, Vec<u8>)]) -> Result<Self, ArtifactError> {
        let spec: TabularServing = crate::algo::artifact::serving(serving)?;
        let TabularSpec { states, actions, mode } = spec.tabular;
        let bytes = files
            .iter()
            .find(|f| f.0 == TABLE_FILE)
            .map(|f| &f.1)
            .ok_or_else(|| ArtifactError::MissingFile(TABLE_FILE.into()))?;
        let table = |problem: String| ArtifactError::Record {
            file: TABLE_FILE.into(),
            problem,
        };
        let policy: Vec<f64> = serde_json::from_slice(bytes).map_err(|e| table(e.to_string()))?;
        if policy.len() != states * actions || actions == 0 {
            return Err(table(format!(
                "{} entries, expected {states} states × {actions} actions",
                policy.len()
            )));
        }
        Ok(Self {
            actions,
            policy,
            deterministic: mode == PolicyMode::Deterministic,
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
        let load_err = |source| PolicyError::Load {
            id: manifest.id.clone(),
            source,
        };
        let (serving, id) = (&manifest.serving, &manifest.id);
        let runtime = match manifest.algorithm.as_str() {
            "bc-all" | "bc-safe" => Runtime::Bc(Box::new(
                BcRuntime::from_serving(serving, &files, device).map_err(load_err)?,
            )),
            "bplc" if serving.get("q_mixture").is_some() => Runtime::QMixture(Box::new(
                QMixtureRuntime::load(serving, &files, device).map_err(load_err)?,
            )),
            "copo" | "bplc" if serving.get("tabular").is_some() => {
                Runtime::Tabular(Box::new(TabularRuntime::load(serving, &files).map_err(load_err)?))
            }
            // Neural COPO and episode-bc: an actor network served like a BC one.
            "copo" | "episode-bc" => Runtime::Bc(Box::new(
                BcRuntime::from_serving(serving, &files, device).map_err(load_err)?,
            )),
            "fisor" => Runtime::Fisor(Box::new(FisorRuntime::load(serving, &files, device).map_err(load_err)?)),
            "sdqc" => Runtime::Sdqc(Box::new(SdqcRuntime::load(serving, &files, device).map_err(load_err)?)),
            other => {
                return Err(PolicyError::Unservable {
                    id: id.clone(),
                    algorithm: other.to_string(),
                });
            }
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

    /// Candidate actions one call computes per observation (`requested`, or the policy's own
    /// count; one for policies that do not sample candidates).
    pub fn candidates_per_action(&self, requested: Option<usize>) -> usize {
        match &self.runtime {
            Runtime::Fisor(f) => requested.unwrap_or(f.candidates),
            Runtime::Sdqc(s) => requested.unwrap_or(s.candidates),
            Runtime::Bc(_) | Runtime::Tabular(_) | Runtime::QMixture(_) => 1,
        }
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
