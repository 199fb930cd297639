//! Baselines: behaviour cloning (BC-All, BC-Safe).

pub mod bc;
pub mod bplc;
