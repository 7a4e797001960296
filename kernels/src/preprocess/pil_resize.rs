//! Pillow's 8-bit separable resize (`Image.resize` with a convolution filter), shared by the SAM and
//! OpenVLA preprocessing: the two passes on the GPU (`pil_resample_u8.wgsl`, recorded into the caller's
//! command batch) and the same arithmetic on the CPU. Coefficients are Pillow's 22-bit fixed-point tables
//! (`taps.rs`); each pass accumulates from one half, shifts, clamps to u8, and the second pass reads the
//! first one's rounded bytes, in Pillow's pass order, so both engines match Pillow bit for bit.

use crate::chunking::{chunks, frames_per_chunk};
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::harness::{Access, CommandBatch, DispatchGrid};
use crate::taps::{AxisTaps, PIL_PRECISION_BITS};
use crate::GpuDevice;

const SOURCE: &str = include_str!("../wgsl/pil_resample_u8.wgsl");
const WORKGROUP: u32 = 64;

/// Whether Pillow runs the vertical pass first. Pillow 13 (the version `.ci/run` pins and the fixtures were
/// made with) does so when the height shrinks by more than twice as many pixels as the width, to make the
/// horizontal pass cheaper. Each pass rounds to uint8, so the order changes results by ±1; found by the
/// random-size comparison with Pillow itself (`tests/preprocess_reference.rs`).
pub fn pil_vertical_first(in_h: usize, in_w: usize, out_h: usize, out_w: usize) -> bool {
    let shrink_h = in_h as i64 - out_h as i64;
    let shrink_w = in_w as i64 - out_w as i64;
    shrink_h > 0 && shrink_h > 2 * shrink_w
}

/// The picture between Pillow's two passes: `[out_h, in_w]` after a vertical first pass, `[in_h, out_w]`
/// after a horizontal one.
pub(crate) fn pil_mid_size(in_h: usize, in_w: usize, out_h: usize, out_w: usize) -> (usize, usize) {
    if pil_vertical_first(in_h, in_w, out_h, out_w) {
        (out_h, in_w)
    } else {
        (in_h, out_w)
    }
}

/// One resize: the row and column tables of an `in_h × in_w` picture.
pub(crate) struct PilResize {
    pub rows: AxisTaps<i32>,
    pub cols: AxisTaps<i32>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ResampleParams {
    items: u32,
    row_items: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    taps: u32,
    /// 1: the input is the packed frames (4 bytes per word); 0: one value per word.
    packed_input: u32,
}

/// One Pillow fixed-point accumulation: start at one half, add weighted samples, shift, clamp to u8.
fn pil_accumulate(taps: &AxisTaps<i32>, output: usize, sample: impl Fn(usize) -> u8) -> u8 {
    let mut acc: i32 = 1 << (PIL_PRECISION_BITS - 1);
    for (i, w) in taps.row(output) {
        acc += i32::from(sample(i)) * w;
    }
    (acc >> PIL_PRECISION_BITS).clamp(0, 255) as u8
}

impl PilResize {
    pub fn in_size(&self) -> (usize, usize) {
        (self.rows.input_len, self.cols.input_len)
    }

    pub fn out_size(&self) -> (usize, usize) {
        (self.rows.output_len, self.cols.output_len)
    }

    pub fn vertical_first(&self) -> bool {
        let ((in_h, in_w), (out_h, out_w)) = (self.in_size(), self.out_size());
        pil_vertical_first(in_h, in_w, out_h, out_w)
    }

    /// The intermediate picture's size (see [`pil_mid_size`]).
    pub fn mid_size(&self) -> (usize, usize) {
        let ((in_h, in_w), (out_h, out_w)) = (self.in_size(), self.out_size());
        pil_mid_size(in_h, in_w, out_h, out_w)
    }

    /// The resized picture (HWC u8) of one HWC u8 picture, on the CPU.
    pub fn reference(&self, picture: &[u8]) -> Vec<u8> {
        let (in_h, in_w) = self.in_size();
        let (out_h, out_w) = self.out_size();
        let horizontal = |values: &[u8], height: usize, width: usize| -> Vec<u8> {
            let mut out = Vec::with_capacity(height * out_w * 3);
            for y in 0..height {
                for ox in 0..out_w {
                    for c in 0..3 {
                        out.push(pil_accumulate(&self.cols, ox, |x| {
                            values[(y * width + x) * 3 + c]
                        }));
                    }
                }
            }
            out
        };
        let vertical = |values: &[u8], width: usize| -> Vec<u8> {
            let mut out = Vec::with_capacity(out_h * width * 3);
            for oy in 0..out_h {
                for x in 0..width {
                    for c in 0..3 {
                        out.push(pil_accumulate(&self.rows, oy, |y| {
                            values[(y * width + x) * 3 + c]
                        }));
                    }
                }
            }
            out
        };
        if self.vertical_first() {
            horizontal(&vertical(picture, in_w), out_h, in_w)
        } else {
            vertical(&horizontal(picture, in_h, in_w), out_w)
        }
    }

    /// Records both passes over `n` frames: `[pixels, mid, small]`, the packed HWC u8 frames → the
    /// intermediate ([`PilResize::mid_size`]) → the resized picture, one value per u32 word.
    fn record(
        &self,
        gpu: &GpuDevice,
        kernel_name: &'static str,
        commands: &mut CommandBatch<'_>,
        n: usize,
        [pixels, mid, small]: [&wgpu::Buffer; 3],
    ) -> Result<()> {
        let bindings = [
            Access::Uniform,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadWrite,
        ];
        let horizontal = gpu.kernel(
            "pil_resample_u8.horizontal",
            SOURCE,
            "horizontal",
            &bindings,
        )?;
        let vertical = gpu.kernel("pil_resample_u8.vertical", SOURCE, "vertical", &bindings)?;
        let col_index = gpu.storage_from("cols.index", &self.cols.index);
        let col_weight = gpu.storage_from("cols.weight", &self.cols.weight);
        let row_index = gpu.storage_from("rows.index", &self.rows.index);
        let row_weight = gpu.storage_from("rows.weight", &self.rows.weight);
        let ((in_h, in_w), (out_h, out_w)) = (self.in_size(), self.out_size());
        let (mid_h, mid_w) = self.mid_size();
        let vertical_first = self.vertical_first();
        // The horizontal pass maps [rows, in_w] to [rows, out_w] and the vertical pass [in_h, cols] to
        // [out_h, cols]: in either order the horizontal pass has the intermediate's rows (mid_h) and the
        // vertical pass its columns (mid_w). The first pass reads the packed frames, the second the
        // one-value-per-word intermediate.
        let h_items = (n * mid_h * out_w) as u64;
        let h_grid = DispatchGrid::for_items(gpu, kernel_name, h_items, WORKGROUP)?;
        let h_params = gpu.uniform_from(
            "horizontal.params",
            &ResampleParams {
                items: h_items as u32,
                row_items: h_grid.row_items,
                in_h: mid_h as u32,
                in_w: in_w as u32,
                out_h: mid_h as u32,
                out_w: out_w as u32,
                taps: self.cols.taps as u32,
                packed_input: u32::from(!vertical_first),
            },
        );
        let v_items = (n * out_h * mid_w) as u64;
        let v_grid = DispatchGrid::for_items(gpu, kernel_name, v_items, WORKGROUP)?;
        let v_params = gpu.uniform_from(
            "vertical.params",
            &ResampleParams {
                items: v_items as u32,
                row_items: v_grid.row_items,
                in_h: in_h as u32,
                in_w: mid_w as u32,
                out_h: out_h as u32,
                out_w: mid_w as u32,
                taps: self.rows.taps as u32,
                packed_input: u32::from(vertical_first),
            },
        );
        let (h_input, h_output, v_input, v_output) = if vertical_first {
            (mid, small, pixels, mid)
        } else {
            (pixels, mid, mid, small)
        };
        let h_pass = (
            &horizontal,
            [&h_params, h_input, &col_index, &col_weight, h_output],
            h_grid,
        );
        let v_pass = (
            &vertical,
            [&v_params, v_input, &row_index, &row_weight, v_output],
            v_grid,
        );
        let passes = if vertical_first {
            [v_pass, h_pass]
        } else {
            [h_pass, v_pass]
        };
        for (kernel, buffers, grid) in passes {
            commands.record(kernel, &buffers, grid)?;
        }
        Ok(())
    }

    /// Resizes `batch` on the GPU and runs the caller's kernel over the resized values, in chunks of frames
    /// that keep every buffer under `buffer_limit`: `then(commands, n, resized, out)` records it for `n`
    /// frames, `resized` holding `[n, out_h, out_w, 3]` values one per u32 word, `out` room for
    /// `floats_per_frame · n` f32. Returns the resized bytes (`[frames, out_h, out_w, 3]`) and the floats.
    pub fn run_then(
        &self,
        gpu: &GpuDevice,
        kernel_name: &'static str,
        batch: &FrameBatch<'_>,
        buffer_limit: u64,
        floats_per_frame: usize,
        mut then: impl FnMut(&mut CommandBatch<'_>, usize, &wgpu::Buffer, &wgpu::Buffer) -> Result<()>,
    ) -> Result<(Vec<u8>, Vec<f32>)> {
        let ((mid_h, mid_w), (out_h, out_w)) = (self.mid_size(), self.out_size());
        let word = 4u64;
        let per_frame = [
            batch.frame_bytes() as u64,
            (mid_h * mid_w * 3) as u64 * word,
            (out_h * out_w * 3) as u64 * word,
            floats_per_frame as u64 * word,
        ];
        let chunk = frames_per_chunk(kernel_name, &per_frame, buffer_limit)?;
        let mut resized = vec![0u8; batch.frames * out_h * out_w * 3];
        let mut floats = vec![0f32; batch.frames * floats_per_frame];
        for (start, end) in chunks(batch.frames, chunk) {
            let part = batch.slice(start, end);
            let n = part.frames;
            let pixels = gpu.storage_from("frames", part.pixels);
            let mid = gpu.storage_output("intermediate", per_frame[1] * n as u64);
            let small = gpu.storage_output("resized", per_frame[2] * n as u64);
            let out = gpu.storage_output("floats", per_frame[3] * n as u64);
            let mut commands = CommandBatch::new(gpu, kernel_name);
            self.record(gpu, kernel_name, &mut commands, n, [&pixels, &mid, &small])?;
            then(&mut commands, n, &small, &out)?;
            commands.submit()?;
            let values: Vec<u32> = gpu.read_back(kernel_name, &small, n * out_h * out_w * 3)?;
            let first = start * out_h * out_w * 3;
            for (slot, value) in resized[first..first + values.len()].iter_mut().zip(values) {
                *slot = value as u8;
            }
            let read: Vec<f32> = gpu.read_back(kernel_name, &out, n * floats_per_frame)?;
            let first = start * floats_per_frame;
            floats[first..first + read.len()].copy_from_slice(&read);
        }
        Ok((resized, floats))
    }
}
