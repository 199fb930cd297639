//! SDQC deployment (Algorithm 2): z_h, V_h^up, V_h^low → branch (REWARD if V_up ≤ 0, TRADEOFF
//! if V_low ≤ 0 < V_up, COST otherwise); N candidates from that branch's EMA policy (DDPM,
//! dropout off) in one batch; return the candidate with the lowest target Q_h.

use burn::tensor::{Device, Tensor};
use serde_json::Value;

use super::config::PolicyCondition;
use super::fast::FastSdqc;
use super::gate::{Branch, Gate, SafeChoice, choose};
use super::nets::{CostStack, RewardStack};
use super::serving::SdqcServing;
use crate::algo::artifact::{self, ArtifactError};
use crate::algo::nn::diffusion::{SamplerNoise, VpSchedule};
use crate::algo::nn::frozen::Engine;
use crate::algo::nn::resnet::EpsNet;
use crate::algo::nn::sampling::{argmax, rank_candidates, sample_candidates};
use crate::algo::nn::{host, tensor2};
use crate::env::eval::{Act, Policy};
use crate::rng::{Rng, rng};

pub struct SdqcRuntime {
    device: Device,
    reward: RewardStack,
    cost: CostStack,
    cost_t: CostStack,
    pi: [EpsNet; 3],
    condition: PolicyCondition,
    schedule: VpSchedule,
    noise: SamplerNoise,
    obs_dim: usize,
    act_dim: usize,
    action_mid: Vec<f32>,
    action_half: Vec<f32>,
    pub candidates: usize,
    pub gate: Gate,
    fast: FastSdqc,
    pub engine: Engine,
    /// Fast engine: threads one action's candidates may be split across (large networks).
    pub candidate_threads: usize,
}

/// What the gate decided for one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub action: Vec<f32>,
    pub branch: Branch,
    pub v_low: f32,
    pub v_up: f32,
    /// Target Q_h of the chosen candidate.
    pub q_h: f32,
    pub candidates: Vec<(Vec<f32>, f32)>,
}

impl SdqcRuntime {
    pub fn load(serving: &Value, files: &[(String, Vec<u8>)], device: &Device) -> Result<Self, ArtifactError> {
        let spec: SdqcServing = artifact::serving(serving)?;
        let (od, ad, enc, hidden) = (spec.obs_dim, spec.act_dim, spec.encoder, spec.critic_hidden);
        let mut g = rng(0); // shapes only; weights come from the records
        let condition = spec.policy_condition;
        let [p0, p1, p2] = condition
            .dims(od, enc.z_dim)
            .map(|cd| EpsNet::new(ad, cd, &spec.policy_net, &mut g, device));
        let stack = |g: &mut Rng| CostStack::new(od, ad, &enc, hidden, g, device);
        let reward = artifact::load(
            files,
            "reward.bpk",
            RewardStack::new(od, ad, &enc, hidden, &mut g, device),
        )?;
        let cost = artifact::load(files, "cost.bpk", stack(&mut g))?;
        let cost_t = artifact::load(files, "cost_target.bpk", stack(&mut g))?;
        let pi = [
            artifact::load(files, "pi_r.bpk", p0)?,
            artifact::load(files, "pi_h.bpk", p1)?,
            artifact::load(files, "pi_to.bpk", p2)?,
        ];
        let schedule = VpSchedule::new(spec.diffusion_steps);
        let mut fast = FastSdqc::new(&reward, &cost, &cost_t, &pi, condition, schedule.steps());
        fast.safe_choice = spec.safe_choice;
        Ok(Self {
            device: device.clone(),
            fast,
            engine: Engine::default(),
            candidate_threads: 2,
            reward,
            cost,
            cost_t,
            pi,
            condition,
            schedule,
            noise: spec.sampler_noise,
            obs_dim: od,
            act_dim: ad,
            action_mid: spec.action_mid,
            action_half: spec.action_half,
            candidates: spec.candidates,
            gate: Gate::All,
        })
    }

    /// How the action is chosen among the candidates (both engines read it from the fast one).
    pub fn set_safe_choice(&mut self, c: SafeChoice) {
        self.fast.safe_choice = c;
    }

    pub fn safe_choice(&self) -> SafeChoice {
        self.fast.safe_choice
    }

    /// V_h^low and V_h^up of one observation (batch of observations: row-major).
    pub fn safety_values(&self, obs: &[f32]) -> Vec<(f32, f32)> {
        let rows = obs.len() / self.obs_dim;
        let zh = self
            .cost
            .enc
            .forward(tensor2(obs.to_vec(), [rows, self.obs_dim], &self.device), None);
        let low = host(self.cost.v_low.forward(zh.clone()));
        let up = host(self.cost.v_up.forward(zh));
        low.into_iter().zip(up).collect()
    }

    /// The gated decision on the configured engine.
    pub fn deploy(&self, obs: &[f32], n: usize, gate: Gate, g: &mut Rng) -> Decision {
        match self.engine {
            Engine::Fast => self.fast.deploy(
                obs,
                n,
                gate,
                &self.schedule,
                self.noise,
                &self.action_mid,
                &self.action_half,
                g,
                self.candidate_threads,
            ),
            Engine::Burn => self.deploy_burn(obs, n, gate, g),
        }
    }

    /// The reference deployment on burn modules (the fast path's golden reference).
    pub fn deploy_burn(&self, obs: &[f32], n: usize, gate: Gate, g: &mut Rng) -> Decision {
        let s = tensor2(obs.to_vec(), [1, self.obs_dim], &self.device);
        let zh = self.cost.enc.forward(s.clone(), None);
        let (v_low, v_up) = (
            host(self.cost.v_low.forward(zh.clone()))[0],
            host(self.cost.v_up.forward(zh.clone()))[0],
        );
        let mut branch = choose(v_up, v_low, gate);
        if self.fast.safe_choice.checks_tradeoff(gate, v_up) {
            let d = self.decide_burn(&s, zh.clone(), Branch::Tradeoff, (v_low, v_up), n, g);
            if d.q_h <= 0.0 {
                return d;
            }
            branch = Branch::Cost;
        }
        self.decide_burn(&s, zh, branch, (v_low, v_up), n, g)
    }

    /// `branch`'s action on burn modules: its candidates, ranked by the target Q_h (or Q_r).
    fn decide_burn(
        &self,
        s: &Tensor<2>,
        zh: Tensor<2>,
        branch: Branch,
        (v_low, v_up): (f32, f32),
        n: usize,
        g: &mut Rng,
    ) -> Decision {
        let ad = self.act_dim;
        let which = branch.policy();
        let zr = || self.reward.enc.forward(s.clone(), None);
        let cond = match (self.condition, branch) {
            (PolicyCondition::State, _) => s.clone(),
            (PolicyCondition::Representations, Branch::Reward) => zr(),
            (PolicyCondition::Representations, Branch::Cost) => zh,
            (PolicyCondition::Representations, Branch::Tradeoff) => Tensor::cat(vec![zr(), zh], 1),
            (PolicyCondition::StateForReward, Branch::Reward) => s.clone(),
            (PolicyCondition::StateForReward, Branch::Cost) => zh,
            (PolicyCondition::StateForReward, Branch::Tradeoff) => Tensor::cat(vec![s.clone(), zh], 1),
        };
        let n = self.fast.safe_choice.candidates(v_low, v_up, n);
        let cond = cond.repeat_dim(0, n);
        let x = sample_candidates(
            &self.pi[which],
            cond,
            n,
            ad,
            &self.schedule,
            self.noise,
            g,
            &self.device,
        );
        let zt = self.cost_t.enc.forward(s.clone(), None).repeat_dim(0, n);
        let xt = tensor2(x.clone(), [n, ad], &self.device);
        let q = host(self.cost_t.q_agg(Tensor::cat(vec![zt, xt.clone()], 1)));
        let (candidates, mut best) = rank_candidates(&x, &q, ad, &self.action_mid, &self.action_half);
        if self.fast.safe_choice.by_reward(v_up) {
            let zr = self.reward.enc.forward(s.clone(), None).repeat_dim(0, n);
            best = argmax(&host(self.reward.q_agg(Tensor::cat(vec![zr, xt], 1))));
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

impl Policy for SdqcRuntime {
    fn act(&mut self, observation: &[f32], rng: &mut Rng) -> Act {
        let d = self.deploy(observation, self.candidates, self.gate, rng);
        Act {
            action: d.action,
            branch: Some(d.branch.as_str().to_string()),
        }
    }
}
