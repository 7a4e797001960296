//! CPU reference of the SAM preprocessing: Pillow's 8-bit two-pass resample (`pil_resize.rs`), then `(x − mean) / std` in f32 and zero padding.

use super::sam::{SamPreprocess, SamPreprocessed};
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::planar::PlanarBatch;

impl SamPreprocess {
    pub(crate) fn run_reference(&self, batch: &FrameBatch<'_>) -> Result<SamPreprocessed> {
        let resize = self.resize(batch)?;
        let (in_h, in_w) = (batch.height, batch.width);
        let ((out_h, out_w), canvas) = (resize.out_size(), self.target_length);
        let mut resized = vec![0u8; batch.frames * out_h * out_w * 3];
        let mut tensor = PlanarBatch::zeros(batch.frames, 3, canvas, canvas);
        for frame in 0..batch.frames {
            let mut values = Vec::with_capacity(in_h * in_w * 3);
            for y in 0..in_h {
                for x in 0..in_w {
                    values.extend((0..3).map(|c| batch.at(frame, y, x, c)));
                }
            }
            let small = resize.reference(&values);
            let frame_out =
                &mut resized[frame * out_h * out_w * 3..(frame + 1) * out_h * out_w * 3];
            frame_out.copy_from_slice(&small);
            for oy in 0..out_h {
                for ox in 0..out_w {
                    for c in 0..3 {
                        let value = frame_out[(oy * out_w + ox) * 3 + c];
                        let offset = tensor.offset(frame, c, oy, ox);
                        tensor.data[offset] =
                            (f32::from(value) - self.pixel_mean[c]) / self.pixel_std[c];
                    }
                }
            }
        }
        Ok(SamPreprocessed {
            resized,
            resized_height: out_h,
            resized_width: out_w,
            tensor,
        })
    }
}
