//! Depth-Anything V2 input preprocessing (`DepthAnythingV2.image2tensor`): keep-aspect "lower bound" resize so
//! the short side reaches `input_size`, both sides rounded to a multiple of 14, OpenCV `INTER_CUBIC`, ImageNet
//! normalisation, HWC u8 → CHW f32. GPU launcher here; the CPU reference is in `depth_anything_reference.rs`.

use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::planar::PlanarBatch;
use crate::resample_f32::{resample_to_planar, ChannelAffine};
use crate::resample_op::{resample_to_planar_tensor, PlanarResample};
use crate::taps::{opencv_cubic, AxisTaps};
use crate::Engine;
use burn::tensor::{Device, Tensor};

pub const KERNEL: &str = "depth_anything_preprocess";
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

#[derive(Debug, Clone, PartialEq)]
pub struct DepthAnythingPreprocess {
    /// Target length of the short side (518 for the official models).
    pub input_size: usize,
    /// Both output sides are multiples of this (the ViT patch size, 14).
    pub multiple_of: usize,
    pub mean: [f64; 3],
    pub std: [f64; 3],
}

impl Default for DepthAnythingPreprocess {
    fn default() -> Self {
        DepthAnythingPreprocess {
            input_size: 518,
            multiple_of: 14,
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
        }
    }
}

impl DepthAnythingPreprocess {
    pub fn with_input_size(input_size: usize) -> Self {
        DepthAnythingPreprocess {
            input_size,
            ..Default::default()
        }
    }

    fn constrain(&self, value: f64) -> usize {
        let m = self.multiple_of as f64;
        // np.round rounds half to even.
        let rounded = (value / m).round_ties_even() * m;
        if rounded < self.input_size as f64 {
            ((value / m).ceil() * m) as usize
        } else {
            rounded as usize
        }
    }

    /// Output (height, width) for an input of `height × width`: the larger of the two scales wins, so the short
    /// side reaches `input_size` ("lower_bound"), and each side is rounded to a multiple of `multiple_of`.
    pub fn output_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        if self.input_size == 0 || self.multiple_of == 0 {
            return Err(KernelError::invalid(
                KERNEL,
                "input_size and multiple_of must be positive",
            ));
        }
        if height == 0 || width == 0 {
            return Err(KernelError::invalid(
                KERNEL,
                format!("zero-sized image ({height}×{width})"),
            ));
        }
        let scale =
            (self.input_size as f64 / height as f64).max(self.input_size as f64 / width as f64);
        Ok((
            self.constrain(scale * height as f64),
            self.constrain(scale * width as f64),
        ))
    }

    pub(crate) fn tables(&self, batch: &FrameBatch<'_>) -> Result<(AxisTaps<f32>, AxisTaps<f32>)> {
        let spec = self.planar_resample(batch.height, batch.width)?;
        Ok((spec.rows, spec.cols))
    }

    /// `(v / 255 − mean) / std` folded into one multiply-add per channel on the 0..255 resampled value.
    fn affine(&self) -> ChannelAffine {
        let mut affine = ChannelAffine {
            scale: [0.0; 3],
            offset: [0.0; 3],
        };
        for c in 0..3 {
            affine.scale[c] = (1.0 / (255.0 * self.std[c])) as f32;
            affine.offset[c] = (-self.mean[c] / self.std[c]) as f32;
        }
        affine
    }

    /// Preprocesses a batch of RGB frames to `[frames, 3, H', W']`.
    pub fn run(&self, engine: Engine<'_>, batch: &FrameBatch<'_>) -> Result<PlanarBatch> {
        let batch = &batch.validated(KERNEL)?;
        match engine {
            Engine::CpuReference => self.run_reference(batch),
            Engine::Wgpu(gpu) => self.run_gpu(gpu, batch, gpu.max_binding_bytes()),
        }
    }

    /// The resample this preprocessing applies to `height × width` frames, as the Burn op takes it.
    pub fn planar_resample(&self, height: usize, width: usize) -> Result<PlanarResample> {
        let (out_h, out_w) = self.output_size(height, width)?;
        Ok(PlanarResample {
            rows: opencv_cubic(height, out_h),
            cols: opencv_cubic(width, out_w),
            affine: self.affine(),
        })
    }

    /// Preprocesses `batch` into a `[frames, 3, H', W']` tensor on `device` without a host round trip: on
    /// Burn's wgpu backend the resample runs on that device (see [`crate::resample_op`]).
    pub fn to_tensor(&self, batch: &FrameBatch<'_>, device: &Device) -> Result<Tensor<4>> {
        let batch = &batch.validated(KERNEL)?;
        let spec = self.planar_resample(batch.height, batch.width)?;
        resample_to_planar_tensor(KERNEL, batch, &spec, device)
    }

    pub(crate) fn run_gpu(
        &self,
        gpu: &crate::GpuDevice,
        batch: &FrameBatch<'_>,
        buffer_limit: u64,
    ) -> Result<PlanarBatch> {
        let (rows, cols) = self.tables(batch)?;
        resample_to_planar(
            gpu,
            KERNEL,
            batch,
            &rows,
            &cols,
            self.affine(),
            buffer_limit,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_rule_matches_the_reference_examples() {
        // The fixture's cases (61×83 → 70×98 at 70, 100×75 → 56×42 at 42) and LIBERO's 128² at 518.
        assert_eq!(
            DepthAnythingPreprocess::with_input_size(70)
                .output_size(61, 83)
                .unwrap(),
            (70, 98)
        );
        assert_eq!(
            DepthAnythingPreprocess::with_input_size(42)
                .output_size(100, 75)
                .unwrap(),
            (56, 42)
        );
        assert_eq!(
            DepthAnythingPreprocess::default()
                .output_size(128, 128)
                .unwrap(),
            (518, 518)
        );
        assert_eq!(
            DepthAnythingPreprocess::default()
                .output_size(480, 640)
                .unwrap(),
            (518, 686)
        );
        assert!(DepthAnythingPreprocess::default()
            .output_size(0, 5)
            .is_err());
    }
}
