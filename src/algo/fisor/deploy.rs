//! FISOR deployment: sample N candidates from the EMA actor with the DDPM sampler (dropout
//! off), score each with the target safety critic (max over the ensemble) and return the one
//! with the lowest Q_h (ties: the first).

use burn::tensor::{Device, Tensor};
use serde_json::Value;

use super::nets::Critics;
use super::serving::FisorServing;
use crate::algo::artifact::{self, ArtifactError};
use crate::algo::nn::diffusion::{SamplerNoise, VpSchedule};
use crate::algo::nn::frozen::eps::FrozenEps;
use crate::algo::nn::frozen::sample::sample_candidates as sample_fast;
use crate::algo::nn::frozen::{Engine, FrozenMlp, with_scratch};
use crate::algo::nn::resnet::EpsNet;
pub use crate::algo::nn::sampling::argmin;
use crate::algo::nn::sampling::{rank_candidates, sample_candidates};
use crate::algo::nn::{host, tensor2};
use crate::env::eval::{Act, Policy};
use crate::rng::{Rng, rng};

/// A loaded FISOR policy on a plain (inference) device.
pub struct FisorRuntime {
    device: Device,
    actor: EpsNet,
    critics: Critics,
    schedule: VpSchedule,
    noise: SamplerNoise,
    obs_dim: usize,
    act_dim: usize,
    action_mid: Vec<f32>,
    action_half: Vec<f32>,
    pub candidates: usize,
    fast: FrozenActor,
    pub engine: Engine,
    /// Fast engine: threads one action's candidates may be split across (large networks).
    pub candidate_threads: usize,
}

/// The fast-path copies of the actor and the target safety critics.
struct FrozenActor {
    actor: FrozenEps,
    q_h: [FrozenMlp; 2],
}

/// What deployment decided for one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Deployed {
    pub action: Vec<f32>,
    /// Q_h of the chosen candidate.
    pub q_h: f32,
    /// Every candidate (in action units) with its Q_h.
    pub candidates: Vec<(Vec<f32>, f32)>,
}

impl FisorRuntime {
    /// Builds the runtime from an artifact's `serving` section and its weight files.
    pub fn load(serving: &Value, files: &[(String, Vec<u8>)], device: &Device) -> Result<Self, ArtifactError> {
        let spec: FisorServing = artifact::serving(serving)?;
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let mut g = rng(0); // shapes only; the weights come from the records
        let actor = EpsNet::new(ad, od, &spec.actor, &mut g, device);
        let critics = Critics::new(
            od,
            ad,
            spec.critic_hidden,
            spec.critic_layers,
            spec.critic_activation,
            &mut g,
            device,
        );
        let actor = artifact::load(files, "actor.bpk", actor)?;
        let critics = artifact::load(files, "target_critics.bpk", critics)?;
        let schedule = VpSchedule::new(spec.diffusion_steps);
        Ok(Self {
            device: device.clone(),
            fast: FrozenActor {
                actor: actor.to_frozen(schedule.steps()),
                q_h: [critics.q_h[0].to_frozen(), critics.q_h[1].to_frozen()],
            },
            engine: Engine::default(),
            candidate_threads: 2,
            actor,
            critics,
            schedule,
            noise: spec.sampler_noise,
            obs_dim: od,
            act_dim: ad,
            action_mid: spec.action_mid,
            action_half: spec.action_half,
            candidates: spec.candidates,
        })
    }

    /// Runs deployment for one observation with `n` candidates on the configured engine.
    pub fn deploy(&self, obs: &[f32], n: usize, g: &mut Rng) -> Deployed {
        match self.engine {
            Engine::Fast => self.deploy_fast(obs, n, g),
            Engine::Burn => self.deploy_burn(obs, n, g),
        }
    }

    fn deploy_fast(&self, obs: &[f32], n: usize, g: &mut Rng) -> Deployed {
        let ad = self.act_dim;
        let f = &self.fast;
        let (x, q) = with_scratch(|s| {
            let mut x = Vec::with_capacity(n * ad);
            sample_fast(
                &f.actor,
                obs,
                n,
                &self.schedule,
                self.noise,
                g,
                self.candidate_threads,
                &mut x,
                s,
            );
            let [q0, q1, tmp, ..] = &mut s.bufs;
            f.q_h[0].forward_shared(obs, &x, n, q0, tmp);
            f.q_h[1].forward_shared(obs, &x, n, q1, tmp);
            let q: Vec<f32> = q0.iter().zip(q1.iter()).map(|(a, b)| a.max(*b)).collect();
            (x, q)
        });
        let (candidates, best) = rank_candidates(&x, &q, ad, &self.action_mid, &self.action_half);
        Deployed {
            action: candidates[best].0.clone(),
            q_h: q[best],
            candidates,
        }
    }

    /// The reference deployment on burn modules (the fast path's golden reference).
    pub fn deploy_burn(&self, obs: &[f32], n: usize, g: &mut Rng) -> Deployed {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let s_rep: Vec<f32> = (0..n).flat_map(|_| obs.iter().copied()).collect();
        let s = tensor2(s_rep, [n, od], &self.device);
        let x = sample_candidates(
            &self.actor,
            s.clone(),
            n,
            ad,
            &self.schedule,
            self.noise,
            g,
            &self.device,
        );
        let sa = Tensor::cat(vec![s, tensor2(x.clone(), [n, ad], &self.device)], 1);
        let q = host(self.critics.q_h_max(sa));
        let (candidates, best) = rank_candidates(&x, &q, ad, &self.action_mid, &self.action_half);
        Deployed {
            action: candidates[best].0.clone(),
            q_h: q[best],
            candidates,
        }
    }
}

impl Policy for FisorRuntime {
    fn act(&mut self, observation: &[f32], rng: &mut Rng) -> Act {
        let d = self.deploy(observation, self.candidates, rng);
        Act::plain(d.action)
    }
}

#[cfg(test)]
mod tests {
    use super::argmin;

    #[test]
    fn argmin_picks_the_lowest_and_the_first_on_ties() {
        assert_eq!(argmin(&[3.0, -1.0, 2.0, -1.0]), 1);
        assert_eq!(argmin(&[0.5]), 0);
    }
}
