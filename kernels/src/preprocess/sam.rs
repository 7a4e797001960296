//! SAM image-encoder preprocessing (`ResizeLongestSide.apply_image` + `Sam.preprocess`): resize so the longest
//! side is `target_length` with Pillow's antialiased 8-bit bilinear, normalise with SAM's pixel mean/std on the
//! 0..255 scale, zero-pad right and bottom to a `target_length²` canvas. GPU launcher here; the CPU reference is
//! in `sam_reference.rs`.

use crate::chunking::{chunks, frames_per_chunk};
use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::harness::{Access, CommandBatch, DispatchGrid};
use crate::planar::PlanarBatch;
use crate::taps::{pil_triangle, AxisTaps};
use crate::{Engine, GpuDevice};

pub const KERNEL: &str = "sam_preprocess";
pub const SAM_PIXEL_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
pub const SAM_PIXEL_STD: [f32; 3] = [58.395, 57.12, 57.375];
const RESAMPLE_SOURCE: &str = include_str!("../wgsl/pil_resample_u8.wgsl");
const NORMALIZE_SOURCE: &str = include_str!("../wgsl/normalize_pad.wgsl");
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

#[derive(Debug, Clone, PartialEq)]
pub struct SamPreprocess {
    /// Longest side after resizing and the side of the square canvas (1024 for SAM and MobileSAM).
    pub target_length: usize,
    pub pixel_mean: [f32; 3],
    pub pixel_std: [f32; 3],
}

impl Default for SamPreprocess {
    fn default() -> Self {
        SamPreprocess {
            target_length: 1024,
            pixel_mean: SAM_PIXEL_MEAN,
            pixel_std: SAM_PIXEL_STD,
        }
    }
}

/// Both results of the SAM preprocessing: the resized image (what SAM's predictor keeps as `input_size`)
/// and the normalised, padded model input.
#[derive(Debug, Clone, PartialEq)]
pub struct SamPreprocessed {
    /// `[frames, resized_height, resized_width, 3]` u8 RGB.
    pub resized: Vec<u8>,
    pub resized_height: usize,
    pub resized_width: usize,
    /// `[frames, 3, target_length, target_length]` f32.
    pub tensor: PlanarBatch,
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

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NormalizeParams {
    items: u32,
    row_items: u32,
    height: u32,
    width: u32,
    canvas: u32,
    pad: [u32; 3],
    mean: [f32; 4],
    std: [f32; 4],
}

impl SamPreprocess {
    pub fn with_target_length(target_length: usize) -> Self {
        SamPreprocess {
            target_length,
            ..Default::default()
        }
    }

    /// Size after `ResizeLongestSide`: each side times `target / longest`, rounded as `int(x + 0.5)`.
    pub fn resized_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        if self.target_length == 0 {
            return Err(KernelError::invalid(
                KERNEL,
                "target_length must be positive",
            ));
        }
        if height == 0 || width == 0 {
            return Err(KernelError::invalid(
                KERNEL,
                format!("zero-sized image ({height}×{width})"),
            ));
        }
        let scale = self.target_length as f64 / height.max(width) as f64;
        let side = |s: usize| ((s as f64 * scale + 0.5) as usize).max(1);
        Ok((side(height), side(width)))
    }

    pub(crate) fn tables(&self, batch: &FrameBatch<'_>) -> Result<(AxisTaps<i32>, AxisTaps<i32>)> {
        let (out_h, out_w) = self.resized_size(batch.height, batch.width)?;
        Ok((
            pil_triangle(batch.height, out_h),
            pil_triangle(batch.width, out_w),
        ))
    }

    pub fn run(&self, engine: Engine<'_>, batch: &FrameBatch<'_>) -> Result<SamPreprocessed> {
        let batch = &batch.validated(KERNEL)?;
        match engine {
            Engine::CpuReference => self.run_reference(batch),
            Engine::Wgpu(gpu) => self.run_gpu(gpu, batch, gpu.max_binding_bytes()),
        }
    }

    pub(crate) fn run_gpu(
        &self,
        gpu: &GpuDevice,
        batch: &FrameBatch<'_>,
        buffer_limit: u64,
    ) -> Result<SamPreprocessed> {
        let (rows, cols) = self.tables(batch)?;
        let (out_h, out_w, canvas) = (rows.output_len, cols.output_len, self.target_length);
        let resample_bindings = [
            Access::Uniform,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadOnly,
            Access::ReadWrite,
        ];
        let horizontal = gpu.kernel(
            "pil_resample_u8.horizontal",
            RESAMPLE_SOURCE,
            "horizontal",
            &resample_bindings,
        )?;
        let vertical = gpu.kernel(
            "pil_resample_u8.vertical",
            RESAMPLE_SOURCE,
            "vertical",
            &resample_bindings,
        )?;
        let normalize = gpu.kernel(
            "normalize_pad",
            NORMALIZE_SOURCE,
            "main",
            &[Access::Uniform, Access::ReadOnly, Access::ReadWrite],
        )?;
        let col_index = gpu.storage_from("cols.index", &cols.index);
        let col_weight = gpu.storage_from("cols.weight", &cols.weight);
        let row_index = gpu.storage_from("rows.index", &rows.index);
        let row_weight = gpu.storage_from("rows.weight", &rows.weight);

        let (in_h, in_w) = (batch.height, batch.width);
        let vertical_first = pil_vertical_first(in_h, in_w, out_h, out_w);
        // The intermediate picture: [out_h, in_w] after a vertical pass, [in_h, out_w] after a horizontal one.
        let (mid_h, mid_w) = if vertical_first {
            (out_h, in_w)
        } else {
            (in_h, out_w)
        };
        let word = 4u64;
        let per_frame = [
            batch.frame_bytes() as u64,
            (mid_h * mid_w * 3) as u64 * word,
            (out_h * out_w * 3) as u64 * word,
            (3 * canvas * canvas) as u64 * word,
        ];
        let chunk = frames_per_chunk(KERNEL, &per_frame, buffer_limit)?;
        let mut resized = vec![0u8; batch.frames * out_h * out_w * 3];
        let mut tensor = PlanarBatch::zeros(batch.frames, 3, canvas, canvas);
        for (start, end) in chunks(batch.frames, chunk) {
            let part = batch.slice(start, end);
            let n = part.frames;
            let pixels = gpu.storage_from("frames", part.pixels);
            let mid = gpu.storage_output("intermediate", per_frame[1] * n as u64);
            let small = gpu.storage_output("resized", per_frame[2] * n as u64);
            let planes = gpu.storage_output("planes", per_frame[3] * n as u64);

            // The horizontal pass maps [rows, in_w] to [rows, out_w] and the vertical pass [in_h, cols] to
            // [out_h, cols]: in either order the horizontal pass has the intermediate's rows (mid_h) and the
            // vertical pass its columns (mid_w).
            // The first pass reads the packed frames, the second the one-value-per-word intermediate.
            let h_items = (n * mid_h * out_w) as u64;
            let h_grid = DispatchGrid::for_items(gpu, KERNEL, h_items, WORKGROUP)?;
            let h_params = gpu.uniform_from(
                "horizontal.params",
                &ResampleParams {
                    items: h_items as u32,
                    row_items: h_grid.row_items,
                    in_h: mid_h as u32,
                    in_w: in_w as u32,
                    out_h: mid_h as u32,
                    out_w: out_w as u32,
                    taps: cols.taps as u32,
                    packed_input: u32::from(!vertical_first),
                },
            );
            let v_items = (n * out_h * mid_w) as u64;
            let v_grid = DispatchGrid::for_items(gpu, KERNEL, v_items, WORKGROUP)?;
            let v_params = gpu.uniform_from(
                "vertical.params",
                &ResampleParams {
                    items: v_items as u32,
                    row_items: v_grid.row_items,
                    in_h: in_h as u32,
                    in_w: mid_w as u32,
                    out_h: out_h as u32,
                    out_w: mid_w as u32,
                    taps: rows.taps as u32,
                    packed_input: u32::from(vertical_first),
                },
            );
            let n_items = (n * canvas * canvas) as u64;
            let n_grid = DispatchGrid::for_items(gpu, KERNEL, n_items, WORKGROUP)?;
            let n_params = gpu.uniform_from(
                "normalize.params",
                &NormalizeParams {
                    items: n_items as u32,
                    row_items: n_grid.row_items,
                    height: out_h as u32,
                    width: out_w as u32,
                    canvas: canvas as u32,
                    pad: [0; 3],
                    mean: [
                        self.pixel_mean[0],
                        self.pixel_mean[1],
                        self.pixel_mean[2],
                        0.0,
                    ],
                    std: [self.pixel_std[0], self.pixel_std[1], self.pixel_std[2], 1.0],
                },
            );
            let mut commands = CommandBatch::new(gpu, KERNEL);
            let (h_input, h_output, v_input, v_output) = if vertical_first {
                (&mid, &small, &pixels, &mid)
            } else {
                (&pixels, &mid, &mid, &small)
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
            commands.record(&normalize, &[&n_params, &small, &planes], n_grid)?;
            commands.submit()?;

            let values: Vec<u32> = gpu.read_back(KERNEL, &small, n * out_h * out_w * 3)?;
            let first = start * out_h * out_w * 3;
            for (slot, value) in resized[first..first + values.len()].iter_mut().zip(values) {
                *slot = value as u8;
            }
            let floats: Vec<f32> = gpu.read_back(KERNEL, &planes, n * 3 * canvas * canvas)?;
            let first = tensor.offset(start, 0, 0, 0);
            tensor.data[first..first + floats.len()].copy_from_slice(&floats);
        }
        Ok(SamPreprocessed {
            resized,
            resized_height: out_h,
            resized_width: out_w,
            tensor,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn longest_side_rule() {
        let sam = SamPreprocess::with_target_length(64);
        assert_eq!(sam.resized_size(61, 83).unwrap(), (47, 64));
        assert_eq!(sam.resized_size(40, 27).unwrap(), (64, 43));
        assert_eq!(
            SamPreprocess::default().resized_size(128, 128).unwrap(),
            (1024, 1024)
        );
        assert!(sam.resized_size(10, 0).is_err());
    }
}
