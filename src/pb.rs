//! Generated protobuf / gRPC types (`proto/warden/v1`).
#![allow(clippy::all, clippy::pedantic)]

tonic::include_proto!("warden.v1");

/// FileDescriptorSet of every Warden proto: serves gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/warden_descriptor.bin"));

/// FileDescriptorSet of `transition.proto` alone: the MCAP schema data for `warden.v1.Transition`.
pub const TRANSITION_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/transition_descriptor.bin"));

/// Schema name of the dataset record.
pub const TRANSITION_SCHEMA_NAME: &str = "warden.v1.Transition";
