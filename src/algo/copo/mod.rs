//! COPO (Polosky et al., ICML 2022): constrained offline policy optimization by projecting the
//! reward-optimal visitation onto the cost-feasible set through the Fenchel–Rockafellar dual.
//! docs/algorithms/copo.md has the derivation and every correction taken here.

pub mod algae;
pub mod bound;
pub mod data;
pub mod dualdice;
pub mod episodes;
pub mod exact;
pub mod metric;
pub mod neural;
pub mod neural_config;
pub mod prepared;
pub mod ratio;
pub mod served;
pub mod serving;
pub mod staged;
pub mod tabular;
pub mod train;

pub use train::{Copo, CopoConfig};
