//! The correlation volume on Burn's cubecl backend: `wgsl/correlation_volume.wgsl` on the tensors' own
//! buffers, one workgroup per (frame, query).

use burn::backend::wgpu::CubeBackend;
use burn::backend::{tensor::FloatTensor, TensorMetadata};

use super::volume::{CorrelationVolume, MAX_RADIUS};
use super::volume_op::CorrelationBackend;
use crate::cube_wgsl::{bindable, empty_f32, grid_for_items, launch, upload, WgslKernel};

const VOLUME: WgslKernel = WgslKernel {
    name: "correlation_volume",
    parts: &[include_str!("../wgsl/correlation_volume.wgsl")],
    row_buffers: &[],
    workgroup: WORKGROUP,
};
/// One invocation per `(2r+1) × (2r+1)` output block: `(2r+1)² ≤ 64` for every radius up to MAX_RADIUS.
const WORKGROUP: u32 = 64;
/// wgpu's default workgroup-memory limit, which every adapter offers.
const WORKGROUP_BYTES: usize = 16_384;

/// `Params` of correlation_volume.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    points: u32,
    frames_per_batch: u32,
    channels: u32,
    height: u32,
    width: u32,
    pairs: u32,
    grid_x: u32,
    pad: u32,
}

/// Channels staged per pass: two `(2r+1)² × chunk` f32 tiles plus the tap tables (32 bytes per support
/// point) must fit the workgroup memory; 32 at most.
fn channel_chunk(patch: usize) -> usize {
    ((WORKGROUP_BYTES / patch).saturating_sub(32) / 8).clamp(1, 32)
}

impl CorrelationBackend for CubeBackend {
    fn correlation_volume(
        maps: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        support: FloatTensor<Self>,
        radius: usize,
    ) -> FloatTensor<Self> {
        assert!(
            radius <= MAX_RADIUS,
            "correlation_volume: radius {radius} exceeds {MAX_RADIUS}"
        );
        let (maps, centres, support) = (bindable(maps), bindable(centres), bindable(support));
        let dims4 = |shape: burn::tensor::Shape| [shape[0], shape[1], shape[2], shape[3]];
        let spec =
            CorrelationVolume::from_dims(dims4(maps.shape()), dims4(support.shape()), radius);
        let (side, patch) = (spec.side(), spec.patch());
        let (m, n) = (spec.frames(), spec.points);
        let pairs = m * n;
        let client = maps.client.clone();
        let (grid, row_items) = grid_for_items(pairs as u64 * u64::from(WORKGROUP), WORKGROUP);
        let params = upload(
            &client,
            &[Params {
                points: n as u32,
                frames_per_batch: spec.frames_per_batch as u32,
                channels: spec.channels as u32,
                height: spec.height as u32,
                width: spec.width as u32,
                pairs: pairs as u32,
                grid_x: row_items / WORKGROUP,
                pad: 0,
            }],
        );
        let volume = empty_f32(&maps, &[m, n, patch * patch]);
        launch(
            &client,
            VOLUME,
            vec![
                ("radius", radius as u32),
                ("side", side as u32),
                ("r2", patch as u32),
                ("chunk", channel_chunk(patch) as u32),
            ],
            grid,
            &[
                &params,
                &maps.handle,
                &centres.handle,
                &support.handle,
                &volume.handle,
            ],
        );
        volume
    }
}
