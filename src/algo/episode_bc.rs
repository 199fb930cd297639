//! `episode-bc`: a soft-weighted behaviour cloning of the dataset's own episodes under a cost
//! budget (docs/algorithms/episode-bc.md). The weights are the projection of the reward-optimal
//! visitation onto mixtures of recorded episodes (`copo::episodes`), with optional cost-to-go
//! credit in the cloning, a mixture actor and a serving-time cost gate. It shares COPO's budget,
//! Algorithm 1 stages A–B (for w_R) and the served-policy estimate, but not its dual, so it is a
//! job algorithm of its own rather than a `copo` option.

use serde_json::Value;

use super::copo::train::{Copo, CopoConfig, Method};
use super::{TrainContext, TrainError, TrainOutcome, Trainer};
use crate::dataset::{Dataset, Space};

/// Validates an `episode-bc` config (COPO's continuous-data keys plus the episode projection's
/// under `neural`) and returns it with every default filled in.
pub fn parse(v: &Value) -> Result<(CopoConfig, Value), crate::algo::config::ConfigError> {
    CopoConfig::parse_as(v, Method::EpisodeBc)
}

pub struct EpisodeBc {
    pub inner: Copo,
}

impl Trainer for EpisodeBc {
    fn run(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        if !matches!(d.observation_space, Space::Box { .. }) {
            return Err(TrainError::Data(
                "`episode-bc` clones recorded episodes with a neural actor and needs a continuous (box) observation space; for discrete datasets use `copo` (its tabular solver) or `bplc`".into(),
            ));
        }
        self.inner.run(d, ctx)
    }
}
