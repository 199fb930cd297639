//! SDQC (Yang, Xu, Zhang 2025): state decoupling with Q-supervised contrastive
//! representations, built on FISOR (docs/algorithms/sdqc.md): three training phases and the
//! gated deployment function.

mod condition;
mod config;
pub mod contrastive;
pub mod critic_losses;
mod deploy;
mod fast;
pub mod fast_critics;
pub mod gate;
mod nets;
mod on_data;
mod phase3_values;
mod serving;
mod train;
mod weights;

pub use config::SdqcConfig;
pub use deploy::{Decision, SdqcRuntime};
pub use nets::{CostStack, RewardStack};
pub use serving::SdqcServing;
pub use train::Sdqc;
