//! The op's contract and its entry point on any Burn device.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::{backend_extension, tensor::FloatTensor, AutodiffBackend, Backend};
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::resample_f32::ChannelAffine;
use crate::taps::AxisTaps;

/// One resample: `rows` map the input height to the output height, `cols` the width; then
/// `out = value · scale + offset` per channel.
#[derive(Debug, Clone)]
pub struct PlanarResample {
    pub rows: AxisTaps<f32>,
    pub cols: AxisTaps<f32>,
    pub affine: ChannelAffine,
}

impl PlanarResample {
    /// The output shape for `frames` frames.
    pub fn output_shape(&self, frames: usize) -> [usize; 4] {
        [frames, 3, self.rows.output_len, self.cols.output_len]
    }
}

/// frames `[n, in_h, in_w, 3]` f32 holding byte values (0..=255) → `[n, 3, out_h, out_w]` f32.
#[backend_extension(Cube, Flex, Autodiff)]
pub trait PlanarResampleBackend: Backend {
    fn resample_to_planar(frames: FloatTensor<Self>, spec: PlanarResample) -> FloatTensor<Self>;
}

/// Preprocessing is never differentiated: under Autodiff it runs on the inner values.
impl<B: Backend + PlanarResampleBackend, C: CheckpointStrategy> PlanarResampleBackend
    for Autodiff<B, C>
{
    fn resample_to_planar(frames: FloatTensor<Self>, spec: PlanarResample) -> FloatTensor<Self> {
        Self::from_inner(B::resample_to_planar(Self::inner(frames), spec))
    }
}

/// Resamples `batch` with `spec` into a `[frames, 3, out_h, out_w]` tensor on `device`: the frames are
/// uploaded once (as f32 byte values) and the result stays on the device.
pub fn resample_to_planar_tensor(
    kernel: &str,
    batch: &FrameBatch<'_>,
    spec: &PlanarResample,
    device: &Device,
) -> Result<Tensor<4>> {
    let frames = frames_tensor(
        kernel,
        batch,
        (spec.rows.input_len, spec.cols.input_len),
        device,
    )?;
    Ok(Tensor::from_dispatch(
        <burn::backend::Dispatch as PlanarResampleBackend>::resample_to_planar(
            frames.into_dispatch(),
            spec.clone(),
        ),
    ))
}

/// `batch` as a `[frames, height, width, 3]` tensor of f32 byte values on `device`, the input of the
/// preprocessing ops, after checking that the op's tap tables were made for `tables_in` (height, width).
pub(crate) fn frames_tensor(
    kernel: &str,
    batch: &FrameBatch<'_>,
    tables_in: (usize, usize),
    device: &Device,
) -> Result<Tensor<4>> {
    if tables_in != (batch.height, batch.width) {
        return Err(KernelError::invalid(
            kernel,
            format!(
                "tap tables for {}×{} frames, given {}×{}",
                tables_in.0, tables_in.1, batch.height, batch.width
            ),
        ));
    }
    let bytes = &batch.pixels[..batch.frames * batch.frame_bytes()];
    let values: Vec<f32> = bytes.iter().map(|&b| f32::from(b)).collect();
    Ok(Tensor::<4>::from_data(
        TensorData::new(values, [batch.frames, batch.height, batch.width, 3]),
        device,
    ))
}
