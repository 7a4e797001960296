//! The resample on Flex: the WGSL kernel's arithmetic on the host (f32, per output pixel: each row tap's
//! horizontal sum in column-tap order, then the rows in row-tap order), frames in parallel with rayon —
//! every value is computed by one fixed sequence of operations, so the thread count changes no bits.

use burn::backend::{ops::FloatTensorOps, tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;
use rayon::prelude::*;

use super::op::{PlanarResample, PlanarResampleBackend};

impl PlanarResampleBackend for Flex {
    fn resample_to_planar(frames: FloatTensor<Self>, spec: PlanarResample) -> FloatTensor<Self> {
        map_frames(frames, |values, n| {
            (resample(values, n, &spec), spec.output_shape(n))
        })
    }
}

/// Runs a preprocessing op's host kernel `f(values, frames)` over a Flex frames tensor's f32 values and
/// wraps what it returns (values and shape) as a tensor on the same device.
pub(crate) fn map_frames(
    frames: FloatTensor<Flex>,
    f: impl FnOnce(&[f32], usize) -> (Vec<f32>, [usize; 4]),
) -> FloatTensor<Flex> {
    let mut frames = frames.to_contiguous();
    if frames.as_slice::<f32>().is_none() {
        frames = Flex::float_cast(frames, burn::tensor::FloatDType::F32).to_contiguous();
    }
    let n = frames.shape()[0];
    let device = frames.device();
    let values = frames
        .as_slice::<f32>()
        .expect("a contiguous f32 Flex tensor has an f32 slice");
    let (out, shape) = f(values, n);
    Flex::float_from_data(TensorData::new(out, shape), &device)
}

/// `[n, in_h, in_w, 3]` → `[n, 3, out_h, out_w]` with `spec`.
pub(super) fn resample(frames: &[f32], n: usize, spec: &PlanarResample) -> Vec<f32> {
    let (in_h, in_w) = (spec.rows.input_len, spec.cols.input_len);
    let (out_h, out_w) = (spec.rows.output_len, spec.cols.output_len);
    let plane = out_h * out_w;
    let mut out = vec![0f32; n * 3 * plane];
    out.par_chunks_mut(3 * plane)
        .zip(frames.par_chunks(in_h * in_w * 3))
        .for_each(|(planes, frame)| {
            for oy in 0..out_h {
                for ox in 0..out_w {
                    let mut acc = [0f32; 3];
                    for (iy, wy) in spec.rows.row(oy) {
                        let mut row = [0f32; 3];
                        for (ix, wx) in spec.cols.row(ox) {
                            let p = (iy * in_w + ix) * 3;
                            for c in 0..3 {
                                row[c] += wx * frame[p + c];
                            }
                        }
                        for c in 0..3 {
                            acc[c] += wy * row[c];
                        }
                    }
                    for c in 0..3 {
                        planes[c * plane + oy * out_w + ox] =
                            acc[c] * spec.affine.scale[c] + spec.affine.offset[c];
                    }
                }
            }
        });
    out
}
