//! FISOR (Zheng et al. 2024), the SDQC paper's main baseline, as its public code does it
//! (docs/algorithms/sdqc.md): IQL-style reward critics, a safety (HJ) critic with a lower
//! expectile value, and one diffusion policy trained by feasibility-guided weighted regression;
//! deployment samples 16 candidates and returns the one with the lowest Q_h.
//!
//! Deviations, all documented in docs/algorithms/sdqc.md: one combined Adam step over the four critic
//! heads (FISOR updates V before Q within an iteration, so its Q target uses the just-updated
//! V); weights are initialised U(±1/√fan_in) instead of Xavier; actions are scaled affinely
//! from the action box to [−1, 1] (DSRL data already lives there).

mod config;
mod deploy;
mod fast_critics;
mod nets;
mod serving;
mod train;

pub use config::FisorConfig;
pub use deploy::{Deployed, FisorRuntime, argmin};
pub use nets::{Critics, Prepared};
pub use serving::FisorServing;
pub use train::Fisor;
