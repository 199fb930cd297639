//! A mixture of greedy Q policies (BPLC on continuous datasets): member networks map an
//! encoded observation to one value per grid action; a member acts by its argmax. The mixture
//! is uniform at the **episode** level, so the member is a function of the call's seed alone —
//! a caller that sends the same seed on every step of an episode follows one member, as the
//! mixture is defined (ActStream and evaluations do this; a unary call with a fresh seed per
//! step mixes per step instead, a different policy). Deterministic mode serves the best
//! response to the game's averaged λ. Every member acts under the training's support rule
//! (argmax over the actions the behaviour classifier deems supported), as it was fitted.

use burn::tensor::Device;
use serde_json::Value;

use crate::algo::artifact::{self, ArtifactError};
use crate::algo::baselines::action_grid::ActionGrid;
use crate::algo::baselines::bc::Encoding;
use crate::algo::baselines::bplc_neural::QMixtureServing;
use crate::algo::baselines::fqi::{Shape, argmax, argmax_allowed, support_of};
use crate::algo::copo::serving::PolicyMode;
use crate::algo::nn::mlp::Mlp;
use crate::algo::nn::{host, tensor2};
use crate::rng::derive;

pub struct QMixtureRuntime {
    device: Device,
    members: Vec<Mlp>,
    deterministic: Option<Mlp>,
    encoding: Encoding,
    grid: ActionGrid,
    /// The behaviour classifier and threshold of the support rule, when the job used one.
    support: Option<(Mlp, f64)>,
}

impl QMixtureRuntime {
    pub fn load(serving: &Value, files: &[(String, Vec<u8>)], device: &Device) -> Result<Self, ArtifactError> {
        let spec: QMixtureServing = artifact::serving(serving)?;
        let QMixtureServing {
            q_mixture: q, encoding, ..
        } = spec;
        let shape = Shape {
            input: encoding.input_dim(),
            hidden: q.hidden,
            layers: q.layers,
            actions: q.grid.len(),
            heads: 1,
        };
        let n = q.members;
        if n == 0 {
            return Err(ArtifactError::Serving("`q_mixture.members`: 0 members".into()));
        }
        let deterministic = q.mode == PolicyMode::Deterministic;
        let members = if deterministic {
            vec![]
        } else {
            (0..n)
                .map(|i| artifact::load(files, &format!("member_{i:03}.bpk"), shape.module(0, device)))
                .collect::<Result<Vec<_>, _>>()?
        };
        let deterministic = if deterministic {
            Some(artifact::load(files, "deterministic.bpk", shape.module(0, device))?)
        } else {
            None
        };
        let tau = q.support_threshold;
        let support = if tau > 0.0 {
            Some((artifact::load(files, "behavior.bpk", shape.module(0, device))?, tau))
        } else {
            None
        };
        Ok(Self {
            device: device.clone(),
            members,
            deterministic,
            encoding,
            grid: q.grid,
            support,
        })
    }

    pub fn is_deterministic(&self) -> bool {
        self.deterministic.is_some()
    }

    /// The member a seed selects (uniform over members for a uniformly drawn seed).
    pub fn member_of(&self, seed: u64) -> usize {
        (derive(seed, 0x6d69_7874) % self.members.len().max(1) as u64) as usize
    }

    pub fn act(&self, obs: &[f32], seed: u64) -> Vec<f32> {
        let net = match &self.deterministic {
            Some(d) => d,
            None => &self.members[self.member_of(seed)],
        };
        let mut x = Vec::with_capacity(self.encoding.input_dim());
        self.encoding.encode(obs, &mut x);
        let x = tensor2(x, [1, self.encoding.input_dim()], &self.device);
        let q = host(net.forward(x.clone()));
        let pick = match &self.support {
            None => argmax(&q),
            Some((b, tau)) => argmax_allowed(&q, &support_of(&host(b.forward(x)), q.len(), *tau)),
        };
        self.grid.action(pick)
    }
}
