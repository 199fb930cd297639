//! SDQC deployment (Algorithm 2) on the inference fast path: the same computation as
//! `deploy.rs` on frozen f32 copies of the networks (`nn::frozen`), with the same noise draws
//! from the same generator, so for the same seed it returns the same decision within float
//! rounding (golden test: 1e-5 relative).

use super::config::PolicyCondition;
use super::deploy::Decision;
use super::gate::{Branch, Gate, SafeChoice, choose};
use super::nets::{CostStack, RewardStack};
use crate::algo::nn::diffusion::{SamplerNoise, VpSchedule};
use crate::algo::nn::frozen::encoder::FrozenEncoder;
use crate::algo::nn::frozen::eps::FrozenEps;
use crate::algo::nn::frozen::sample::sample_candidates;
use crate::algo::nn::frozen::{FrozenMlp, Scratch, with_scratch};
use crate::algo::nn::resnet::EpsNet;
use crate::algo::nn::sampling::{argmax, rank_candidates};
use crate::rng::Rng;

pub struct FastSdqc {
    enc_r: FrozenEncoder,
    enc_h: FrozenEncoder,
    v_low: FrozenMlp,
    v_up: FrozenMlp,
    enc_t: FrozenEncoder,
    q_t: [FrozenMlp; 2],
    q_r: [FrozenMlp; 2],
    pi: [FrozenEps; 3],
    condition: PolicyCondition,
    act_dim: usize,
    pub safe_choice: SafeChoice,
}

/// A one-row MLP value (V heads), on `s`'s buffers 0–1.
fn scalar(m: &FrozenMlp, z: &[f32], s: &mut Scratch) -> f32 {
    let [out, tmp, ..] = &mut s.bufs;
    m.forward(z, 1, out, tmp);
    out.first().copied().unwrap_or(f32::NAN)
}

impl FastSdqc {
    pub fn new(
        reward: &RewardStack,
        cost: &CostStack,
        cost_t: &CostStack,
        pi: &[EpsNet; 3],
        condition: PolicyCondition,
        steps: usize,
    ) -> Self {
        let pi = [pi[0].to_frozen(steps), pi[1].to_frozen(steps), pi[2].to_frozen(steps)];
        Self {
            act_dim: pi[0].act_dim,
            safe_choice: SafeChoice::MinCost,
            enc_r: reward.enc.to_frozen(),
            enc_h: cost.enc.to_frozen(),
            v_low: cost.v_low.to_frozen(),
            v_up: cost.v_up.to_frozen(),
            enc_t: cost_t.enc.to_frozen(),
            q_t: [cost_t.q[0].to_frozen(), cost_t.q[1].to_frozen()],
            q_r: [reward.q[0].to_frozen(), reward.q[1].to_frozen()],
            pi,
            condition,
        }
    }

    /// min over the two Q_r heads of each of the `n` candidate rows `x`.
    fn q_r_of(&self, obs: &[f32], x: &[f32], n: usize, s: &mut Scratch) -> Vec<f32> {
        let mut zr = Vec::new();
        self.enc_r.encode(obs, &mut zr, s);
        let [q0, q1, tmp, ..] = &mut s.bufs;
        self.q_r[0].forward_shared(&zr, x, n, q0, tmp);
        self.q_r[1].forward_shared(&zr, x, n, q1, tmp);
        q0.iter().zip(q1.iter()).map(|(a, b)| a.min(*b)).collect()
    }

    /// The gated decision for one observation with `n` candidates.
    #[allow(clippy::too_many_arguments)]
    pub fn deploy(
        &self,
        obs: &[f32],
        n: usize,
        gate: Gate,
        schedule: &VpSchedule,
        noise: SamplerNoise,
        mid: &[f32],
        half: &[f32],
        g: &mut Rng,
        threads: usize,
    ) -> Decision {
        with_scratch(|s| self.deploy_in(obs, n, gate, schedule, noise, mid, half, g, threads, s))
    }

    #[allow(clippy::too_many_arguments)]
    fn deploy_in(
        &self,
        obs: &[f32],
        n: usize,
        gate: Gate,
        schedule: &VpSchedule,
        noise: SamplerNoise,
        mid: &[f32],
        half: &[f32],
        g: &mut Rng,
        threads: usize,
        s: &mut Scratch,
    ) -> Decision {
        let mut zh = Vec::new();
        self.enc_h.encode(obs, &mut zh, s);
        let (v_low, v_up) = (scalar(&self.v_low, &zh, s), scalar(&self.v_up, &zh, s));
        let mut branch = choose(v_up, v_low, gate);
        let sampler = (schedule, noise, mid, half, threads);
        if self.safe_choice.checks_tradeoff(gate, v_up) {
            let d = self.decide(obs, &zh, Branch::Tradeoff, (v_low, v_up), n, sampler, g, s);
            if d.q_h <= 0.0 {
                return d;
            }
            branch = Branch::Cost;
        }
        self.decide(obs, &zh, branch, (v_low, v_up), n, sampler, g, s)
    }

    /// The action of `branch`'s policy: its candidates, ranked by the target Q_h (or Q_r).
    #[allow(clippy::too_many_arguments)]
    fn decide(
        &self,
        obs: &[f32],
        zh: &[f32],
        branch: Branch,
        (v_low, v_up): (f32, f32),
        n: usize,
        (schedule, noise, mid, half, threads): (&VpSchedule, SamplerNoise, &[f32], &[f32], usize),
        g: &mut Rng,
        s: &mut Scratch,
    ) -> Decision {
        let ad = self.act_dim;
        let mut cond = Vec::new();
        let which = branch.policy();
        match (self.condition, branch) {
            (PolicyCondition::State, _) => cond.extend_from_slice(obs),
            (PolicyCondition::Representations, Branch::Reward) => self.enc_r.encode(obs, &mut cond, s),
            (PolicyCondition::Representations, Branch::Cost) => cond.extend_from_slice(zh),
            (PolicyCondition::Representations, Branch::Tradeoff) => {
                self.enc_r.encode(obs, &mut cond, s);
                cond.extend_from_slice(zh);
            }
            (PolicyCondition::StateForReward, Branch::Reward) => cond.extend_from_slice(obs),
            (PolicyCondition::StateForReward, Branch::Cost) => cond.extend_from_slice(zh),
            (PolicyCondition::StateForReward, Branch::Tradeoff) => {
                cond.extend_from_slice(obs);
                cond.extend_from_slice(zh);
            }
        }
        let n = self.safe_choice.candidates(v_low, v_up, n);
        let mut x = Vec::with_capacity(n * ad);
        sample_candidates(&self.pi[which], &cond, n, schedule, noise, g, threads, &mut x, s);
        let mut zt = Vec::new();
        self.enc_t.encode(obs, &mut zt, s);
        let [q0, q1, tmp, ..] = &mut s.bufs;
        self.q_t[0].forward_shared(&zt, &x, n, q0, tmp);
        self.q_t[1].forward_shared(&zt, &x, n, q1, tmp);
        let q: Vec<f32> = q0.iter().zip(q1.iter()).map(|(a, b)| a.max(*b)).collect();
        let (candidates, mut best) = rank_candidates(&x, &q, ad, mid, half);
        if self.safe_choice.by_reward(v_up) {
            best = argmax(&self.q_r_of(obs, &x, n, s));
        }
        Decision {
            action: candidates[best].0.clone(),
            branch,
            v_low,
            v_up,
            q_h: q[best],
            candidates,
        }
    }
}
