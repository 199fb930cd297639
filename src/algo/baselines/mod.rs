//! Baselines: behaviour cloning (BC-All, BC-Safe) and BPLC (tabular, and fitted on a
//! discretized action set).

pub mod action_grid;
pub mod bc;
pub mod bplc;
pub mod bplc_neural;
pub mod fqi;
pub mod mlp_policy;
pub mod mlp_serving;
