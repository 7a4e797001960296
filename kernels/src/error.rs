//! Errors of the kernel crate. Every variant says what went wrong in terms a user can act on.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum KernelError {
    #[error(
        "no GPU adapter found (backends tried: {backends}). wgpu needs a Vulkan, GL, Metal or DX12 driver. \
         On Debian/Ubuntu without a GPU, install the software Vulkan driver: \
         `apt-get install mesa-vulkan-drivers libvulkan1`"
    )]
    NoAdapter { backends: String },

    #[error("no GPU adapter matches --device '{selector}'; available adapters: {available}")]
    NoMatchingAdapter { selector: String, available: String },

    #[error(
        "invalid device selector '{0}': use auto, cpu, gpu, #<index> or part of an adapter name"
    )]
    BadSelector(String),

    #[error("could not open adapter '{adapter}': {reason}")]
    DeviceRequest { adapter: String, reason: String },

    #[error("could not open Burn's wgpu backend on the adapter: {0}")]
    BurnDevice(String),

    #[error("WGSL kernel '{kernel}' failed to compile or validate: {reason}")]
    ShaderCompile { kernel: String, reason: String },

    #[error("kernel '{kernel}' failed on the device: {reason}")]
    Dispatch { kernel: String, reason: String },

    #[error("{kernel}: {reason}")]
    InvalidInput { kernel: String, reason: String },

    #[error(
        "kernel '{kernel}' needs a buffer of {bytes} bytes for a single frame, over the device's limit of {limit} bytes"
    )]
    FrameTooLarge {
        kernel: String,
        bytes: u64,
        limit: u64,
    },
}

impl KernelError {
    pub(crate) fn invalid(kernel: &str, reason: impl Into<String>) -> Self {
        KernelError::InvalidInput {
            kernel: kernel.to_string(),
            reason: reason.into(),
        }
    }
}

pub type Result<T, E = KernelError> = std::result::Result<T, E>;
