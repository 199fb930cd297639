//! SDQC (Yang, Xu, Zhang 2025): state decoupling with Q-supervised contrastive
//! representations, built on FISOR. This module holds the pieces that are done: the
//! contrastive loss and the deployment gate; the three-phase trainer is not implemented yet.

pub mod contrastive;
pub mod gate;
