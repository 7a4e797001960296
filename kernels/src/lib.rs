//! deltavla's GPU layer: wgpu device bring-up, a small harness for our own WGSL compute kernels, and the
//! preprocessing kernels of the label models. Every kernel has a plain-Rust CPU reference; callers choose
//! with [`Engine`].

pub mod activation;
pub mod attention;
pub mod axis_taps;
mod capabilities;
mod chunking;
pub mod correlation;
mod cube_wgsl;
pub mod dense;
mod device;
mod error;
mod frames;
pub mod harness;
mod host_device;
#[cfg(test)]
mod host_test_inputs;
pub mod pil_canvas_op;
mod planar;
pub mod preprocess;
pub mod qkv_attention;
pub mod reduce;
mod resample_f32;
pub mod resample_op;
/// The resampling tap tables the preprocessing kernels gather with (defined in `deltavla-core`).
use deltavla_core::taps;
/// Test helpers (fixtures, tolerances, the shared test device, per-engine test macros), for this crate's tests
/// and its dependents' (`features = ["testing"]`); not part of the library.
#[cfg(any(test, feature = "testing"))]
pub mod testing;
pub mod tracking;
mod uninit;
pub mod vq;

pub use capabilities::{CooperativeMatrixShape, ShaderCapabilities};
pub use device::{list_adapters, AdapterSummary, DeviceOptions, DeviceSelector, GpuDevice};
pub use error::{KernelError, Result};
pub use frames::FrameBatch;
pub use host_device::is_host_device;
pub use planar::PlanarBatch;
pub use resample_f32::ChannelAffine;
/// The wgpu crate the kernels are built on (for adapter types in callers).
pub use wgpu;

/// Where a kernel runs: the plain-Rust reference on the host, or the WGSL kernel on a wgpu device.
#[derive(Debug, Clone, Copy)]
pub enum Engine<'a> {
    CpuReference,
    Wgpu(&'a GpuDevice),
}

impl Engine<'_> {
    pub fn name(&self) -> String {
        match self {
            Engine::CpuReference => "cpu-reference".to_string(),
            Engine::Wgpu(gpu) => format!("wgpu: {}", gpu.describe()),
        }
    }
}
