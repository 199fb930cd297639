//! The integration tests, one binary (each module was its own binary once; linking burn, tonic
//! and sqlx into every one of them cost more than the tests' own compile). Real servers on
//! ephemeral ports and real data directories; every module's own doc says what it covers.
//! Three suites stay in binaries of their own because they own process-wide state:
//! `tests/otlp.rs` (the tracing subscriber), `tests/hostile/memory.rs` (peak RSS) and
//! `tests/hostile/fuzz.rs` (a counting allocator).

#[path = "../common/mod.rs"]
mod common;

mod architecture;
mod auth;
mod bplc_continuous;
mod cli;
mod copo;
mod copo_neural;
mod crash_resume;
mod dataset_rejections;
mod dataset_upload;
mod demo;
mod earlier_artifacts;
mod environments;
mod eval_checkpoints;
mod fast_inference;
mod fisor;
mod hazard_nav_luck;
mod hj_exact;
mod hostile;
mod jobs;
mod operations;
mod policy_serving;
mod python_client;
mod python_interop;
mod sdqc;
mod sdqc_behaviour;
mod training;
