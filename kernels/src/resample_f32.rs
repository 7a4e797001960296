//! Launcher for `wgsl/resample_f32.wgsl`: packed u8 RGB frames → planar f32 through per-axis tap tables and a
//! per-channel affine map. Shared by the Depth-Anything (cubic) and CoTracker (bilinear) preprocessing.

use std::sync::Arc;

use crate::chunking::{chunks, frames_per_chunk};
use crate::device::GpuDevice;
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::harness::{Access, CommandBatch, ComputeKernel, DispatchGrid};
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
    let resample = GpuResample::new(gpu, rows, cols, affine)?;
    let (out_h, out_w) = (rows.output_len, cols.output_len);
    let chunk = frames_per_chunk(kernel, &resample.bytes_per_frame(batch), buffer_limit)?;
    let mut out = PlanarBatch::zeros(batch.frames, 3, out_h, out_w);
    for (start, end) in chunks(batch.frames, chunk) {
        let part = batch.slice(start, end);
        let mut commands = CommandBatch::new(gpu, kernel);
        let planes = resample.record(gpu, kernel, &mut commands, &part)?;
        commands.submit()?;
        let values: Vec<f32> = gpu.read_back(kernel, &planes, part.frames * 3 * out_h * out_w)?;
        let first = out.offset(start, 0, 0, 0);
        out.data[first..first + values.len()].copy_from_slice(&values);
    }
    Ok(out)
}

/// The resample's kernels and tap tables on one device, ready to be recorded into a caller's command
/// batch (so that a following kernel can read the planes where they are).
pub(crate) struct GpuResample<'t> {
    horizontal: Arc<ComputeKernel>,
    vertical: Arc<ComputeKernel>,
    rows: &'t AxisTaps<f32>,
    cols: &'t AxisTaps<f32>,
    affine: ChannelAffine,
    row_index: wgpu::Buffer,
    row_weight: wgpu::Buffer,
    col_index: wgpu::Buffer,
    col_weight: wgpu::Buffer,
}

impl<'t> GpuResample<'t> {
    pub(crate) fn new(
        gpu: &GpuDevice,
        rows: &'t AxisTaps<f32>,
        cols: &'t AxisTaps<f32>,
        affine: ChannelAffine,
    ) -> Result<Self> {
        Ok(GpuResample {
            horizontal: gpu.kernel("resample_f32.horizontal", SOURCE, "horizontal", &BINDINGS)?,
            vertical: gpu.kernel("resample_f32.vertical", SOURCE, "vertical", &BINDINGS)?,
            row_index: gpu.storage_from("rows.index", &rows.index),
            row_weight: gpu.storage_from("rows.weight", &rows.weight),
            col_index: gpu.storage_from("cols.index", &cols.index),
            col_weight: gpu.storage_from("cols.weight", &cols.weight),
            rows,
            cols,
            affine,
        })
    }

    /// Device bytes one frame of `batch` takes: its packed pixels, the intermediate rows, the planes.
    pub(crate) fn bytes_per_frame(&self, batch: &FrameBatch<'_>) -> [u64; 3] {
        let (out_h, out_w) = (self.rows.output_len, self.cols.output_len);
        [
            batch.frame_bytes() as u64,
            (batch.height * out_w * 3 * 4) as u64,
            (3 * out_h * out_w * 4) as u64,
        ]
    }

    /// Uploads `part`'s pixels and records both passes; returns the `[frames, 3, out_h, out_w]` planes
    /// buffer, filled once `commands` is submitted.
    pub(crate) fn record(
        &self,
        gpu: &GpuDevice,
        kernel: &str,
        commands: &mut CommandBatch<'_>,
        part: &FrameBatch<'_>,
    ) -> Result<wgpu::Buffer> {
        let (out_h, out_w) = (self.rows.output_len, self.cols.output_len);
        let affine = self.affine;
        let params = |items: u64, grid: DispatchGrid, taps: usize| Params {
            items: items as u32,
            row_items: grid.row_items,
            in_h: part.height as u32,
            in_w: part.width as u32,
            out_h: out_h as u32,
            out_w: out_w as u32,
            taps: taps as u32,
            pad: 0,
            scale: [affine.scale[0], affine.scale[1], affine.scale[2], 0.0],
            offset: [affine.offset[0], affine.offset[1], affine.offset[2], 0.0],
        };
        let [_, mid_frame, out_frame] = self.bytes_per_frame(part);
        let h_items = (part.frames * part.height * out_w) as u64;
        let h_grid = DispatchGrid::for_items(gpu, kernel, h_items, WORKGROUP)?;
        let v_items = (part.frames * out_h * out_w) as u64;
        let v_grid = DispatchGrid::for_items(gpu, kernel, v_items, WORKGROUP)?;
        let h_params = gpu.uniform_from(
            "horizontal.params",
            &params(h_items, h_grid, self.cols.taps),
        );
        let v_params =
            gpu.uniform_from("vertical.params", &params(v_items, v_grid, self.rows.taps));
        let pixels = gpu.storage_from("frames", part.pixels);
        let mid = gpu.storage_output("rows", mid_frame * part.frames as u64);
        let planes = gpu.storage_output("planes", out_frame * part.frames as u64);
        let unused = gpu.storage_output("unused", 4);
        commands.record(
            &self.horizontal,
            &[
                &h_params,
                &pixels,
                &self.col_index,
                &self.col_weight,
                &mid,
                &unused,
            ],
            h_grid,
        )?;
        commands.record(
            &self.vertical,
            &[
                &v_params,
                &pixels,
                &self.row_index,
                &self.row_weight,
                &mid,
                &planes,
            ],
            v_grid,
        )?;
        Ok(planes)
    }
}
