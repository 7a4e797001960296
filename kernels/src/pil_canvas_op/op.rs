//! The op's contract and its entry point on any Burn device.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::{backend_extension, tensor::FloatTensor, AutodiffBackend, Backend};
use burn::tensor::{Device, Tensor};

use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::preprocess::pil_resize::{pil_mid_size, pil_vertical_first};
use crate::resample_op::op::frames_tensor;
use crate::taps::AxisTaps;

/// One model input: `rows`/`cols` are Pillow's 22-bit fixed-point tables from the frame's size to the
/// resized picture's; the resized picture is normalised per channel and placed at the top left of a
/// `canvas × canvas` square of zeros.
#[derive(Debug, Clone)]
pub struct PilCanvas {
    pub rows: AxisTaps<i32>,
    pub cols: AxisTaps<i32>,
    pub canvas: usize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl PilCanvas {
    /// The output shape for `frames` frames.
    pub fn output_shape(&self, frames: usize) -> [usize; 4] {
        [frames, 3, self.canvas, self.canvas]
    }

    /// Whether Pillow runs the vertical pass first for this resize (when the height shrinks by more than
    /// twice as many pixels as the width; see `preprocess/pil_resize.rs`).
    pub fn vertical_first(&self) -> bool {
        pil_vertical_first(
            self.rows.input_len,
            self.cols.input_len,
            self.rows.output_len,
            self.cols.output_len,
        )
    }

    /// The picture between the two passes (`[out_h, in_w]` or `[in_h, out_w]`, by the pass order).
    pub fn mid_size(&self) -> (usize, usize) {
        pil_mid_size(
            self.rows.input_len,
            self.cols.input_len,
            self.rows.output_len,
            self.cols.output_len,
        )
    }
}

/// frames `[n, in_h, in_w, 3]` f32 holding byte values (0..=255) → `[n, 3, canvas, canvas]` f32.
#[backend_extension(Cube, Flex, Autodiff)]
pub trait PilCanvasBackend: Backend {
    fn pil_canvas(frames: FloatTensor<Self>, spec: PilCanvas) -> FloatTensor<Self>;
}

/// Preprocessing is never differentiated: under Autodiff it runs on the inner values.
impl<B: Backend + PilCanvasBackend, C: CheckpointStrategy> PilCanvasBackend for Autodiff<B, C> {
    fn pil_canvas(frames: FloatTensor<Self>, spec: PilCanvas) -> FloatTensor<Self> {
        Self::from_inner(B::pil_canvas(Self::inner(frames), spec))
    }
}

/// Computes `spec`'s model input of every frame of `batch` as a `[frames, 3, canvas, canvas]` tensor on
/// `device`: the frames are uploaded once (as f32 byte values) and the result stays on the device.
pub fn pil_canvas_tensor(
    kernel: &str,
    batch: &FrameBatch<'_>,
    spec: &PilCanvas,
    device: &Device,
) -> Result<Tensor<4>> {
    if spec.rows.output_len > spec.canvas || spec.cols.output_len > spec.canvas {
        return Err(KernelError::invalid(
            kernel,
            format!(
                "a {}×{} picture does not fit a {} canvas",
                spec.rows.output_len, spec.cols.output_len, spec.canvas
            ),
        ));
    }
    let frames = frames_tensor(
        kernel,
        batch,
        (spec.rows.input_len, spec.cols.input_len),
        device,
    )?;
    Ok(Tensor::from_dispatch(
        <burn::backend::Dispatch as PilCanvasBackend>::pil_canvas(
            frames.into_dispatch(),
            spec.clone(),
        ),
    ))
}
