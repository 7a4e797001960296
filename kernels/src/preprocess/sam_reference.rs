//! CPU reference of the SAM preprocessing: Pillow's 8-bit two-pass resample in plain integer arithmetic,
//! then `(x − mean) / std` in f32 and zero padding.

use super::sam::{SamPreprocess, SamPreprocessed};
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::planar::PlanarBatch;
use crate::taps::{AxisTaps, PIL_PRECISION_BITS};

/// One Pillow fixed-point accumulation: start at one half, add weighted samples, shift, clamp to u8.
fn pil_accumulate(taps: &AxisTaps<i32>, output: usize, sample: impl Fn(usize) -> u8) -> u8 {
    let mut acc: i32 = 1 << (PIL_PRECISION_BITS - 1);
    for (i, w) in taps.row(output) {
        acc += i32::from(sample(i)) * w;
    }
    (acc >> PIL_PRECISION_BITS).clamp(0, 255) as u8
}

impl SamPreprocess {
    pub(crate) fn run_reference(&self, batch: &FrameBatch<'_>) -> Result<SamPreprocessed> {
        let (rows, cols) = self.tables(batch)?;
        let (out_h, out_w, canvas) = (rows.output_len, cols.output_len, self.target_length);
        let mut resized = vec![0u8; batch.frames * out_h * out_w * 3];
        let mut horizontal = vec![0u8; batch.height * out_w * 3];
        let mut tensor = PlanarBatch::zeros(batch.frames, 3, canvas, canvas);
        for frame in 0..batch.frames {
            for y in 0..batch.height {
                for ox in 0..out_w {
                    for c in 0..3 {
                        horizontal[(y * out_w + ox) * 3 + c] =
                            pil_accumulate(&cols, ox, |x| batch.at(frame, y, x, c));
                    }
                }
            }
            let frame_out =
                &mut resized[frame * out_h * out_w * 3..(frame + 1) * out_h * out_w * 3];
            for oy in 0..out_h {
                for ox in 0..out_w {
                    for c in 0..3 {
                        let value =
                            pil_accumulate(&rows, oy, |y| horizontal[(y * out_w + ox) * 3 + c]);
                        frame_out[(oy * out_w + ox) * 3 + c] = value;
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
