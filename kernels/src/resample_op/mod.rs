//! The preprocessing resample (u8 RGB frames → planar f32 through per-axis tap tables and a per-channel
//! affine map, as `resample_f32.rs` runs it on our own wgpu harness) as a Burn op, so that on Burn's wgpu
//! backend the model input is computed on the model's device and never read back: the WGSL kernel on the
//! cubecl backend (`cube_launch.rs`), the same arithmetic on the host for Flex (`host.rs`). The
//! preprocessing's CPU references (f64, OpenCV's order) are the independent check.

mod cube_launch;
pub(crate) mod host;
pub(crate) mod op;

pub use op::{resample_to_planar_tensor, PlanarResample, PlanarResampleBackend};
