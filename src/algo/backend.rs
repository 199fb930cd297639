//! The compute backend is a configuration choice (`compute.backend`). Both are pure-Rust CPU
//! backends: `flex` (burn 0.22's recommended one, 2–4× faster here) and `ndarray`.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ComputeBackend {
    Flex,
    Ndarray,
}

impl ComputeBackend {
    /// The plain (non-autodiff) device of this backend.
    pub fn device(self) -> burn::tensor::Device {
        match self {
            ComputeBackend::Flex => burn::tensor::Device::flex(),
            #[allow(deprecated)] // burn-ndarray is on the project card and stays supported
            ComputeBackend::Ndarray => burn::tensor::Device::ndarray(),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            ComputeBackend::Flex => "flex",
            ComputeBackend::Ndarray => "ndarray",
        }
    }
}
