//! Network building blocks.

pub mod mlp;
