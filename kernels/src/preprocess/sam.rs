//! SAM image-encoder preprocessing (`ResizeLongestSide.apply_image` + `Sam.preprocess`): resize so the longest
//! side is `target_length` with Pillow's antialiased 8-bit bilinear, normalise with SAM's pixel mean/std on the
//! 0..255 scale, zero-pad right and bottom to a `target_length²` canvas. GPU launcher here; the CPU reference is
//! in `sam_reference.rs`.

use burn::tensor::{Device, Tensor};

use super::pil_resize::PilResize;
use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::harness::{Access, DispatchGrid};
use crate::pil_canvas_op::{pil_canvas_tensor, PilCanvas};
use crate::planar::PlanarBatch;
use crate::taps::pil_triangle;
use crate::{Engine, GpuDevice};

pub const KERNEL: &str = "sam_preprocess";
pub const SAM_PIXEL_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
pub const SAM_PIXEL_STD: [f32; 3] = [58.395, 57.12, 57.375];
const NORMALIZE_SOURCE: &str = include_str!("../wgsl/normalize_pad.wgsl");
const WORKGROUP: u32 = 64;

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

    pub(crate) fn resize(&self, batch: &FrameBatch<'_>) -> Result<PilResize> {
        let (out_h, out_w) = self.resized_size(batch.height, batch.width)?;
        Ok(PilResize {
            rows: pil_triangle(batch.height, out_h),
            cols: pil_triangle(batch.width, out_w),
        })
    }

    /// The model input this preprocessing computes from `height × width` frames, as the Burn op takes it.
    pub fn canvas_spec(&self, height: usize, width: usize) -> Result<PilCanvas> {
        let (out_h, out_w) = self.resized_size(height, width)?;
        Ok(PilCanvas {
            rows: pil_triangle(height, out_h),
            cols: pil_triangle(width, out_w),
            canvas: self.target_length,
            mean: self.pixel_mean,
            std: self.pixel_std,
        })
    }

    /// Preprocesses `batch` into the `[frames, 3, target_length, target_length]` model input on `device`
    /// without a host round trip: on Burn's wgpu backend the resize runs on that device (see
    /// [`crate::pil_canvas_op`]). The resized pictures themselves are not returned.
    pub fn to_tensor(&self, batch: &FrameBatch<'_>, device: &Device) -> Result<Tensor<4>> {
        let batch = &batch.validated(KERNEL)?;
        let spec = self.canvas_spec(batch.height, batch.width)?;
        pil_canvas_tensor(KERNEL, batch, &spec, device)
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
        let resize = self.resize(batch)?;
        let ((out_h, out_w), canvas) = (resize.out_size(), self.target_length);
        let normalize = gpu.kernel(
            "normalize_pad",
            NORMALIZE_SOURCE,
            "main",
            &[Access::Uniform, Access::ReadOnly, Access::ReadWrite],
        )?;
        let (resized, floats) = resize.run_then(
            gpu,
            KERNEL,
            batch,
            buffer_limit,
            3 * canvas * canvas,
            |commands, n, small, planes| {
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
                commands.record(&normalize, &[&n_params, small, planes], n_grid)
            },
        )?;
        let tensor = PlanarBatch {
            frames: batch.frames,
            channels: 3,
            height: canvas,
            width: canvas,
            data: floats,
        };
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
