//! Launcher for `wgsl/resample_f32.wgsl`: packed u8 RGB frames → planar f32 through per-axis tap tables and a
//! per-channel affine map. Shared by the Depth-Anything (cubic) and CoTracker (bilinear) preprocessing.

use crate::chunking::{chunks, frames_per_chunk};
use crate::device::GpuDevice;
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::harness::{Access, CommandBatch, DispatchGrid};
use crate::planar::PlanarBatch;
use crate::taps::AxisTaps;

const SOURCE: &str = include_str!("wgsl/resample_f32.wgsl");
const WORKGROUP: u32 = 64;

/// `out = resampled · scale + offset`, per RGB channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelAffine {
    pub scale: [f32; 3],
    pub offset: [f32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    items: u32,
    row_items: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    taps_y: u32,
    taps_x: u32,
    scale: [f32; 4],
    offset: [f32; 4],
}

/// Resamples every frame of `batch` with the `rows`/`cols` tables on `gpu`, splitting the batch so that no
/// buffer exceeds `buffer_limit` bytes.
pub fn resample_to_planar(
    gpu: &GpuDevice,
    kernel: &str,
    batch: &FrameBatch<'_>,
    rows: &AxisTaps<f32>,
    cols: &AxisTaps<f32>,
    affine: ChannelAffine,
    buffer_limit: u64,
) -> Result<PlanarBatch> {
    let (out_h, out_w) = (rows.output_len, cols.output_len);
    let compiled = gpu.kernel(
        "resample_f32",
        SOURCE,
        "main",
        &[
            Access::Uniform,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadWrite,
        ],
    )?;
    let y_index = gpu.storage_from("rows.index", &rows.index);
    let y_weight = gpu.storage_from("rows.weight", &rows.weight);
    let x_index = gpu.storage_from("cols.index", &cols.index);
    let x_weight = gpu.storage_from("cols.weight", &cols.weight);

    let in_frame = batch.frame_bytes() as u64;
    let out_frame = (3 * out_h * out_w * 4) as u64;
    let chunk = frames_per_chunk(kernel, &[in_frame, out_frame], buffer_limit)?;
    let mut out = PlanarBatch::zeros(batch.frames, 3, out_h, out_w);
    for (start, end) in chunks(batch.frames, chunk) {
        let part = batch.slice(start, end);
        let items = (part.frames * out_h * out_w) as u64;
        let grid = DispatchGrid::for_items(gpu, kernel, items, WORKGROUP)?;
        let params = Params {
            items: items as u32,
            row_items: grid.row_items,
            in_h: batch.height as u32,
            in_w: batch.width as u32,
            out_h: out_h as u32,
            out_w: out_w as u32,
            taps_y: rows.taps as u32,
            taps_x: cols.taps as u32,
            scale: [affine.scale[0], affine.scale[1], affine.scale[2], 0.0],
            offset: [affine.offset[0], affine.offset[1], affine.offset[2], 0.0],
        };
        let uniform = gpu.uniform_from("params", &params);
        let pixels = gpu.storage_from("frames", part.pixels);
        let planes = gpu.storage_output("planes", out_frame * part.frames as u64);
        let mut commands = CommandBatch::new(gpu, kernel);
        commands.record(
            &compiled,
            &[
                &uniform, &pixels, &y_index, &y_weight, &x_index, &x_weight, &planes,
            ],
            grid,
        )?;
        commands.submit()?;
        let values: Vec<f32> = gpu.read_back(kernel, &planes, part.frames * 3 * out_h * out_w)?;
        let first = out.offset(start, 0, 0, 0);
        out.data[first..first + values.len()].copy_from_slice(&values);
    }
    Ok(out)
}
