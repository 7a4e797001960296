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
    taps: u32,
    pad: u32,
    scale: [f32; 4],
    offset: [f32; 4],
}

const BINDINGS: [Access; 6] = [
    Access::Uniform,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadWrite,
    Access::ReadWrite,
];

/// Resamples every frame of `batch` with the `rows`/`cols` tables on `gpu` (horizontal pass, then vertical),
/// splitting the batch so that no buffer exceeds `buffer_limit` bytes.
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
    let horizontal = gpu.kernel("resample_f32.horizontal", SOURCE, "horizontal", &BINDINGS)?;
    let vertical = gpu.kernel("resample_f32.vertical", SOURCE, "vertical", &BINDINGS)?;
    let row_index = gpu.storage_from("rows.index", &rows.index);
    let row_weight = gpu.storage_from("rows.weight", &rows.weight);
    let col_index = gpu.storage_from("cols.index", &cols.index);
    let col_weight = gpu.storage_from("cols.weight", &cols.weight);

    let in_frame = batch.frame_bytes() as u64;
    let mid_frame = (batch.height * out_w * 3 * 4) as u64;
    let out_frame = (3 * out_h * out_w * 4) as u64;
    let chunk = frames_per_chunk(kernel, &[in_frame, mid_frame, out_frame], buffer_limit)?;
    let mut out = PlanarBatch::zeros(batch.frames, 3, out_h, out_w);
    for (start, end) in chunks(batch.frames, chunk) {
        let part = batch.slice(start, end);
        let params = |items: u64, grid: DispatchGrid, taps: usize| Params {
            items: items as u32,
            row_items: grid.row_items,
            in_h: batch.height as u32,
            in_w: batch.width as u32,
            out_h: out_h as u32,
            out_w: out_w as u32,
            taps: taps as u32,
            pad: 0,
            scale: [affine.scale[0], affine.scale[1], affine.scale[2], 0.0],
            offset: [affine.offset[0], affine.offset[1], affine.offset[2], 0.0],
        };
        let h_items = (part.frames * batch.height * out_w) as u64;
        let h_grid = DispatchGrid::for_items(gpu, kernel, h_items, WORKGROUP)?;
        let v_items = (part.frames * out_h * out_w) as u64;
        let v_grid = DispatchGrid::for_items(gpu, kernel, v_items, WORKGROUP)?;
        let h_params = gpu.uniform_from("horizontal.params", &params(h_items, h_grid, cols.taps));
        let v_params = gpu.uniform_from("vertical.params", &params(v_items, v_grid, rows.taps));
        let pixels = gpu.storage_from("frames", part.pixels);
        let mid = gpu.storage_output("rows", mid_frame * part.frames as u64);
        let planes = gpu.storage_output("planes", out_frame * part.frames as u64);
        let unused = gpu.storage_output("unused", 4);
        let mut commands = CommandBatch::new(gpu, kernel);
        commands.record(
            &horizontal,
            &[&h_params, &pixels, &col_index, &col_weight, &mid, &unused],
            h_grid,
        )?;
        commands.record(
            &vertical,
            &[&v_params, &pixels, &row_index, &row_weight, &mid, &planes],
            v_grid,
        )?;
        commands.submit()?;
        let values: Vec<f32> = gpu.read_back(kernel, &planes, part.frames * 3 * out_h * out_w)?;
        let first = out.offset(start, 0, 0, 0);
        out.data[first..first + values.len()].copy_from_slice(&values);
    }
    Ok(out)
}
