//! Algorithm 1 on continuous data that did not come from a reward-optimal policy: stage A
//! (AlgaeDICE π_R, `algae`), stage B (the DICE ratio w_R = d^{π_R}/d^D, `ratio`), stage C (the
//! projection with E_{d^R}[h] = E_D[w_R·h], `neural`).
//!
//! One checkpoint stream for the job: each stage writes its own checkpoints, and [`StageCtx`]
//! wraps every one in an envelope that names the stage and carries what the finished stages
//! produced (π_R's weights, w_R), with the job-wide step (stage offset + the stage's step) so
//! checkpoints stay ordered. A resumed job starts in the envelope's stage with its state.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::neural::{self, Objective, Outcome, Projection};
use super::prepared::Prepared;
use super::{algae, ratio};
use crate::algo::checkpoint;
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::registry::CutError;
use crate::algo::{Progress, Stop, TrainContext, TrainError};
use crate::rng::{derive, rng};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
enum Stage {
    RewardPolicy,
    Ratio,
    Projection,
}

/// Checkpoint phase names (`registry::truncate_at_checkpoint` knows them).
pub const PHASE_REWARD_POLICY: &str = "reward-policy";
pub const PHASE_RATIO: &str = "ratio";
pub const PHASE_PROJECTION: &str = "weighted-projection";

impl Stage {
    fn phase(self) -> &'static str {
        match self {
            Stage::RewardPolicy => PHASE_REWARD_POLICY,
            Stage::Ratio => PHASE_RATIO,
            Stage::Projection => PHASE_PROJECTION,
        }
    }
}

#[derive(Serialize, Deserialize)]
struct Envelope {
    stage: Stage,
    /// Result blocks of the finished stages ("reward_policy", "reward_ratio").
    summaries: serde_json::Map<String, Value>,
}

/// What the finished stages hand on, as checkpoint blobs.
#[derive(Default)]
struct Carry {
    summaries: serde_json::Map<String, Value>,
    blobs: Vec<(&'static str, Vec<u8>)>,
}

impl Carry {
    fn blob(&self, name: &str, stage: &str) -> Result<&[u8], TrainError> {
        self.blobs
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, b)| &b[..])
            .ok_or_else(|| TrainError::Checkpoint(format!("the {stage}-stage checkpoint lacks `{name}`")))
    }
}

/// The job's context as one stage sees it.
struct StageCtx<'a> {
    outer: &'a mut dyn TrainContext,
    stage: Stage,
    offset: u64,
    carry: &'a Carry,
    resume: Option<Vec<u8>>,
}

impl TrainContext for StageCtx<'_> {
    fn device(&self) -> burn::tensor::Device {
        self.outer.device()
    }
    fn attempt(&self) -> u32 {
        self.outer.attempt()
    }
    fn report(&mut self, progress: &Progress) {
        self.outer.report(progress);
    }
    fn stop_requested(&self) -> Option<Stop> {
        self.outer.stop_requested()
    }
    fn save_checkpoint(&mut self, _: &str, step: u64, data: Vec<u8>, is_final: bool) -> Result<(), TrainError> {
        let mut blobs: Vec<(&str, &[u8])> = vec![("inner", &data[..])];
        blobs.extend(self.carry.blobs.iter().map(|(n, b)| (*n, &b[..])));
        let env = Envelope {
            stage: self.stage,
            summaries: self.carry.summaries.clone(),
        };
        let bytes = checkpoint::encode(&env, &blobs)?;
        let last = self.stage == Stage::Projection;
        self.outer
            .save_checkpoint(self.stage.phase(), self.offset + step, bytes, is_final && last)
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        Ok(self.resume.take())
    }
}

fn policy_shell(c: &algae::AlgaeConfig, p: &Prepared, dev: &burn::tensor::Device) -> Mlp {
    Mlp::new(p.od, c.hidden, c.layers, 2 * p.ad, Activation::Relu, &mut rng(0), dev)
}

/// Stage C on `p` (w_R from `p.w_r`, ≡ 1 when absent): the paper's dual, or the episode
/// projection of `episode-bc`.
pub(super) fn project(
    c: &neural::NeuralConfig,
    o: &Objective,
    seed: u64,
    policy_stochastic: bool,
    budget_source: &str,
    p: &Prepared,
    ctx: &mut dyn TrainContext,
) -> Result<Outcome, TrainError> {
    match c.projection {
        Projection::Dual => neural::train(c, o, seed, policy_stochastic, budget_source, p, ctx),
        Projection::Episodes => super::episodes::train(c, o, seed, policy_stochastic, budget_source, p, ctx),
    }
}

/// Runs stages A–C on `p` (whose `w_r` this fills) and returns stage C's outcome with the
/// earlier stages' summaries in its result.
pub(super) fn run(
    c: &neural::NeuralConfig,
    o: &Objective,
    seed: u64,
    policy_stochastic: bool,
    budget_source: &str,
    p: &mut Prepared,
    ctx: &mut dyn TrainContext,
) -> Result<Outcome, TrainError> {
    let (mut stage, mut inner, mut carry) = (Stage::RewardPolicy, None, Carry::default());
    if let Some(bytes) = ctx.load_checkpoint()? {
        let (env, blobs): (Envelope, _) = checkpoint::decode(&bytes)?;
        stage = env.stage;
        carry.summaries = env.summaries;
        inner = Some(checkpoint::blob(&blobs, "inner")?.to_vec());
        for name in ["reward_policy", "ratio"] {
            if let Ok(b) = checkpoint::blob(&blobs, name) {
                carry.blobs.push((name, b.to_vec()));
            }
        }
    }
    let plain = ctx.device();
    let take = |stage_now: Stage, inner: &mut Option<Vec<u8>>| if stage == stage_now { inner.take() } else { None };
    let a_steps = c.reward_policy.steps;

    // Stage B needs π_R: trained here, or restored from the envelope.
    let w = if stage == Stage::Projection {
        checkpoint::f32s(carry.blob("ratio", PHASE_PROJECTION)?, "ratio")?
    } else {
        let pi_r = if stage == Stage::RewardPolicy {
            let mut sc = StageCtx {
                stage: Stage::RewardPolicy,
                offset: 0,
                carry: &carry,
                resume: take(Stage::RewardPolicy, &mut inner),
                outer: ctx,
            };
            let out = algae::train(&c.reward_policy, derive(seed, 11), p, &mut sc)?;
            carry.summaries.insert("reward_policy".into(), out.summary);
            carry
                .blobs
                .push(("reward_policy", checkpoint::module_bytes(&out.actor)?));
            out.actor
        } else {
            let blob = carry.blob("reward_policy", PHASE_RATIO)?;
            checkpoint::load_module(policy_shell(&c.reward_policy, p, &plain), blob)?
        };
        let mut sc = StageCtx {
            stage: Stage::Ratio,
            offset: a_steps,
            carry: &carry,
            resume: take(Stage::Ratio, &mut inner),
            outer: ctx,
        };
        let (w, summary) = ratio::train(&c.ratio, c.gamma, derive(seed, 12), p, &pi_r, &mut sc)?;
        carry.summaries.insert("reward_ratio".into(), summary);
        // π_R is not needed past stage B.
        carry.blobs = vec![("ratio", checkpoint::f32_bytes(&w))];
        w
    };
    if w.len() != p.c.len() {
        return Err(TrainError::Checkpoint(format!(
            "the checkpoint's w_R has {} values for {} transitions",
            w.len(),
            p.c.len()
        )));
    }
    if !w.iter().any(|x| *x > 0.0) {
        return Err(TrainError::Compute(
            "the ratio estimator gave w_R = 0 at every transition; train it longer (`neural.ratio.steps`) or check the data's coverage of π_R".into(),
        ));
    }
    p.w_r = Some(w);
    let mut sc = StageCtx {
        stage: Stage::Projection,
        offset: a_steps + c.ratio.steps,
        carry: &carry,
        resume: take(Stage::Projection, &mut inner),
        outer: ctx,
    };
    let mut out = project(c, o, seed, policy_stochastic, budget_source, p, &mut sc)?;
    for (k, v) in &carry.summaries {
        out.result[k.as_str()] = v.clone();
    }
    Ok(out)
}

/// The projection's own step at a checkpoint of the staged run, if the checkpoint holds a policy.
pub fn projection_step(config: &Value, phase: &str, step: u64) -> Result<u64, CutError> {
    let n = |k: &str| config.pointer(k).and_then(Value::as_u64).unwrap_or(0);
    match phase {
        PHASE_REWARD_POLICY | PHASE_RATIO => Err(CutError::NoPolicy {
            phase: phase.to_string(),
            what: "COPO's",
            kind: "stage",
            holds: format!(
                " (Algorithm 1 stage {}); only `{PHASE_PROJECTION}` checkpoints hold a COPO policy",
                if phase == PHASE_RATIO { "B" } else { "A" }
            ),
        }),
        PHASE_PROJECTION => {
            let before = n("/neural/reward_policy/steps") + n("/neural/ratio/steps");
            CutError::step_within(step, before, "the projection", "stages A–B")
        }
        other => Err(CutError::UnknownPhase(other.to_string())),
    }
}
