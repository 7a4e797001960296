//! CPU reference of OpenVLA's processor: Pillow's two-pass 8-bit bicubic resize (`pil_resize.rs`), then
//! `pixel_value` per channel.

use super::openvla::{pixel_value, OpenvlaPreprocess, OpenvlaPreprocessed};
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::planar::PlanarBatch;

impl OpenvlaPreprocess {
    pub(crate) fn run_reference(&self, batch: &FrameBatch<'_>) -> Result<OpenvlaPreprocessed> {
        let resize = self.resize(batch)?;
        let size = self.size;
        let plane = size * size;
        let mut resized = Vec::with_capacity(batch.frames * plane * 3);
        let mut tensor = PlanarBatch::zeros(batch.frames, 6, size, size);
        for frame in 0..batch.frames {
            let mut picture = Vec::with_capacity(batch.height * batch.width * 3);
            for y in 0..batch.height {
                for x in 0..batch.width {
                    picture.extend((0..3).map(|c| batch.at(frame, y, x, c)));
                }
            }
            let small = resize.reference(&picture);
            let first = tensor.offset(frame, 0, 0, 0);
            for (p, rgb) in small.chunks_exact(3).enumerate() {
                for c in 0..6 {
                    tensor.data[first + c * plane + p] = pixel_value(rgb[c % 3], c);
                }
            }
            resized.extend_from_slice(&small);
        }
        Ok(OpenvlaPreprocessed { resized, tensor })
    }
}
