//! CoTracker3's correlation volume (the model's hot spot) as a Burn op: for every frame and query, the
//! `(2r+1)²` support points around the query's current position, sampled bilinearly from that frame's
//! feature map, dotted with the `(2r+1)²` points of the query's own patch — `(2r+1)⁴` values, without
//! materialising the sampled patches. WGSL on the cubecl backend (`cube_launch.rs`), the same algorithm
//! on the host for Flex (`host_kernel.rs`, parallel and deterministic), the plain-Burn gather + matmul they
//! are measured against (`plain_burn.rs`), and an f64 CPU reference on host slices (`volume_reference.rs`).

mod cube_launch;
mod flex_launch;
mod host_kernel;
mod plain_burn;
mod volume;
mod volume_op;
mod volume_reference;

pub use volume::{support_offsets, CorrelationVolume, MAX_CHANNELS, MAX_RADIUS};
pub use volume_op::{correlation_volume, correlation_volume_plain, CorrelationBackend};
