//! Policy artifacts (and, later, the inference runtime).

pub mod artifact;
pub mod runtime;
