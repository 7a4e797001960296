//! CoTracker3 input preprocessing (`CoTrackerPredictor`): bilinear resize with `align_corners=True` to the model
//! resolution, and the model's own mapping of 0..255 to [−1, 1]; plus the matching query-point scaling.
//! GPU launcher here; the CPU reference is in `cotracker_reference.rs`.

use burn::tensor::{Device, Tensor};

use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::planar::PlanarBatch;
use crate::resample_f32::{resample_to_planar, ChannelAffine};
use crate::resample_op::{resample_to_planar_tensor, PlanarResample};
use crate::taps::{align_corners_linear, AxisTaps};
use crate::{Engine, GpuDevice};

pub const KERNEL: &str = "cotracker_preprocess";

/// What the resized values are mapped to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValueRange {
    /// 0..255 as `F.interpolate` returns them (what the predictor passes on).
    Raw255,
    /// `2 · v / 255 − 1`, the range the CoTracker3 network computes on.
    SignedUnit,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CotrackerPreprocess {
    /// Model resolution (height, width); CoTracker3's is 384 × 512.
    pub height: usize,
    pub width: usize,
    pub range: ValueRange,
}

impl Default for CotrackerPreprocess {
    fn default() -> Self {
        CotrackerPreprocess {
            height: 384,
            width: 512,
            range: ValueRange::SignedUnit,
        }
    }
}

impl CotrackerPreprocess {
    fn check(&self, batch_height: usize, batch_width: usize) -> Result<()> {
        if self.height == 0 || self.width == 0 {
            return Err(KernelError::invalid(
                KERNEL,
                "model resolution must be positive",
            ));
        }
        if batch_height == 0 || batch_width == 0 {
            return Err(KernelError::invalid(KERNEL, "zero-sized image"));
        }
        Ok(())
    }

    pub(crate) fn tables(&self, batch: &FrameBatch<'_>) -> Result<(AxisTaps<f32>, AxisTaps<f32>)> {
        self.check(batch.height, batch.width)?;
        Ok((
            align_corners_linear(batch.height, self.height),
            align_corners_linear(batch.width, self.width),
        ))
    }

    fn affine(&self) -> ChannelAffine {
        match self.range {
            ValueRange::Raw255 => ChannelAffine {
                scale: [1.0; 3],
                offset: [0.0; 3],
            },
            ValueRange::SignedUnit => ChannelAffine {
                scale: [2.0 / 255.0; 3],
                offset: [-1.0; 3],
            },
        }
    }

    /// Resizes a batch of frames (a clip: frame = time step) to `[frames, 3, height, width]`.
    pub fn run(&self, engine: Engine<'_>, batch: &FrameBatch<'_>) -> Result<PlanarBatch> {
        let batch = &batch.validated(KERNEL)?;
        match engine {
            Engine::CpuReference => self.run_reference(batch),
            Engine::Wgpu(gpu) => self.run_gpu(gpu, batch, gpu.max_binding_bytes()),
        }
    }

    /// The resample this preprocessing applies to `batch`: row and column tables and the value mapping.
    pub(crate) fn resample(
        &self,
        batch: &FrameBatch<'_>,
    ) -> Result<(AxisTaps<f32>, AxisTaps<f32>, ChannelAffine)> {
        let (rows, cols) = self.tables(batch)?;
        Ok((rows, cols, self.affine()))
    }

    /// Resizes `batch` into a `[frames, 3, height, width]` tensor on `device` without a host round trip: on
    /// Burn's wgpu backend the resample runs on that device (see [`crate::resample_op`]).
    pub fn to_tensor(&self, batch: &FrameBatch<'_>, device: &Device) -> Result<Tensor<4>> {
        let batch = &batch.validated(KERNEL)?;
        let (rows, cols) = self.tables(batch)?;
        let spec = PlanarResample {
            rows,
            cols,
            affine: self.affine(),
        };
        resample_to_planar_tensor(KERNEL, batch, &spec, device)
    }

    pub(crate) fn run_gpu(
        &self,
        gpu: &GpuDevice,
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

    /// Scales query points `(t, x, y)` given in input pixels to the model resolution, as the predictor does:
    /// `x · (W'−1)/(W−1)`, `y · (H'−1)/(H−1)`, factors rounded to f32. Inputs one pixel wide or high have no
    /// such scale and are an error.
    pub fn scale_queries(
        &self,
        queries: &mut [[f32; 3]],
        input_height: usize,
        input_width: usize,
    ) -> Result<()> {
        self.check(input_height, input_width)?;
        if input_height < 2 || input_width < 2 {
            return Err(KernelError::invalid(
                KERNEL,
                format!("queries cannot be scaled from a {input_height}×{input_width} input"),
            ));
        }
        let fx = ((self.width - 1) as f64 / (input_width - 1) as f64) as f32;
        let fy = ((self.height - 1) as f64 / (input_height - 1) as f64) as f32;
        for query in queries {
            query[1] *= fx;
            query[2] *= fy;
        }
        Ok(())
    }
}
