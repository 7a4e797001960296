//! CPU reference of the SAM preprocessing: Pillow's 8-bit two-pass resample in plain integer arithmetic, in
//! Pillow's pass order (see `pil_vertical_first`), then `(x − mean) / std` in f32 and zero padding.

use super::sam::{pil_vertical_first, SamPreprocess, SamPreprocessed};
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
        let (in_h, in_w) = (batch.height, batch.width);
        let (out_h, out_w, canvas) = (rows.output_len, cols.output_len, self.target_length);
        let vertical_first = pil_vertical_first(in_h, in_w, out_h, out_w);
        let mut resized = vec![0u8; batch.frames * out_h * out_w * 3];
        let mut tensor = PlanarBatch::zeros(batch.frames, 3, canvas, canvas);
        for frame in 0..batch.frames {
            let frame_out =
                &mut resized[frame * out_h * out_w * 3..(frame + 1) * out_h * out_w * 3];
            if vertical_first {
                // [out_h, in_w] after the vertical pass, then the horizontal pass.
                let mut mid = vec![0u8; out_h * in_w * 3];
                for oy in 0..out_h {
                    for x in 0..in_w {
                        for c in 0..3 {
                            mid[(oy * in_w + x) * 3 + c] =
                                pil_accumulate(&rows, oy, |y| batch.at(frame, y, x, c));
                        }
                    }
                }
                for oy in 0..out_h {
                    for ox in 0..out_w {
                        for c in 0..3 {
                            frame_out[(oy * out_w + ox) * 3 + c] =
                                pil_accumulate(&cols, ox, |x| mid[(oy * in_w + x) * 3 + c]);
                        }
                    }
                }
            } else {
                // [in_h, out_w] after the horizontal pass, then the vertical pass.
                let mut mid = vec![0u8; in_h * out_w * 3];
                for y in 0..in_h {
                    for ox in 0..out_w {
                        for c in 0..3 {
                            mid[(y * out_w + ox) * 3 + c] =
                                pil_accumulate(&cols, ox, |x| batch.at(frame, y, x, c));
                        }
                    }
                }
                for oy in 0..out_h {
                    for ox in 0..out_w {
                        for c in 0..3 {
                            frame_out[(oy * out_w + ox) * 3 + c] =
                                pil_accumulate(&rows, oy, |y| mid[(y * out_w + ox) * 3 + c]);
                        }
                    }
                }
            }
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
