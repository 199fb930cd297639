//! Warden: safe offline reinforcement learning as a service.
//!
//! The rooms and what each may import: `docs/architecture.md`.

pub mod algo;
pub mod auth;
pub mod bench;
pub mod bench_act;
pub mod client;
pub mod config;
pub mod dataset;
pub mod env;
pub mod error;
pub mod jobs;
pub mod pb;
pub mod policy;
pub mod report;
pub mod rng;
pub mod server;
pub mod service;
pub mod store;
pub mod telemetry;
