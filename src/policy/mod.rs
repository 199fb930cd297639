//! Policy artifacts and the inference runtime.

pub mod artifact;
pub mod q_mixture;
pub mod runtime;
