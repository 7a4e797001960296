//! The op on Flex: Pillow's two passes in integer arithmetic (`PilResize::reference`, bit for bit Pillow's),
//! then `(x − mean) / std` in f32 and the zero padding, frames in parallel with rayon — each frame is
//! computed by one fixed sequence of operations, so the thread count changes no bits.

use burn::backend::{tensor::FloatTensor, Flex};
use rayon::prelude::*;

use super::op::{PilCanvas, PilCanvasBackend};
use crate::preprocess::pil_resize::PilResize;
use crate::resample_op::host::map_frames;

impl PilCanvasBackend for Flex {
    fn pil_canvas(frames: FloatTensor<Self>, spec: PilCanvas) -> FloatTensor<Self> {
        map_frames(frames, |values, n| {
            (canvas_planes(values, n, &spec), spec.output_shape(n))
        })
    }
}

/// `[n, in_h, in_w, 3]` byte values → `[n, 3, canvas, canvas]` with `spec`.
fn canvas_planes(frames: &[f32], n: usize, spec: &PilCanvas) -> Vec<f32> {
    let resize = PilResize {
        rows: spec.rows.clone(),
        cols: spec.cols.clone(),
    };
    let (in_h, in_w) = resize.in_size();
    let (out_h, out_w) = resize.out_size();
    let canvas = spec.canvas;
    let plane = canvas * canvas;
    let mut out = vec![0f32; n * 3 * plane];
    out.par_chunks_mut(3 * plane)
        .zip(frames.par_chunks(in_h * in_w * 3))
        .for_each(|(planes, frame)| {
            // The frames tensor holds byte values, so the cast is exact.
            let bytes: Vec<u8> = frame.iter().map(|&v| v as u8).collect();
            let small = resize.reference(&bytes);
            for y in 0..out_h {
                for x in 0..out_w {
                    for c in 0..3 {
                        planes[c * plane + y * canvas + x] =
                            (f32::from(small[(y * out_w + x) * 3 + c]) - spec.mean[c])
                                / spec.std[c];
                    }
                }
            }
        });
    out
}
