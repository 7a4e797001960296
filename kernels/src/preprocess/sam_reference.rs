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

/// One RGB picture, HWC.
struct Picture {
    height: usize,
    width: usize,
    values: Vec<u8>,
}

impl Picture {
    fn at(&self, y: usize, x: usize, c: usize) -> u8 {
        self.values[(y * self.width + x) * 3 + c]
    }

    /// Pillow's horizontal pass: every row resampled to `cols.output_len` columns.
    fn horizontal(&self, cols: &AxisTaps<i32>) -> Picture {
        let width = cols.output_len;
        let mut values = Vec::with_capacity(self.height * width * 3);
        for y in 0..self.height {
            for ox in 0..width {
                for c in 0..3 {
                    values.push(pil_accumulate(cols, ox, |x| self.at(y, x, c)));
                }
            }
        }
        Picture {
            height: self.height,
            width,
            values,
        }
    }

    /// Pillow's vertical pass: every column resampled to `rows.output_len` rows.
    fn vertical(&self, rows: &AxisTaps<i32>) -> Picture {
        let height = rows.output_len;
        let mut values = Vec::with_capacity(height * self.width * 3);
        for oy in 0..height {
            for x in 0..self.width {
                for c in 0..3 {
                    values.push(pil_accumulate(rows, oy, |y| self.at(y, x, c)));
                }
            }
        }
        Picture {
            height,
            width: self.width,
            values,
        }
    }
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
            let mut values = Vec::with_capacity(in_h * in_w * 3);
            for y in 0..in_h {
                for x in 0..in_w {
                    values.extend((0..3).map(|c| batch.at(frame, y, x, c)));
                }
            }
            let picture = Picture {
                height: in_h,
                width: in_w,
                values,
            };
            // Each pass rounds to u8, so the order is Pillow's.
            let small = if vertical_first {
                picture.vertical(&rows).horizontal(&cols)
            } else {
                picture.horizontal(&cols).vertical(&rows)
            };
            let frame_out =
                &mut resized[frame * out_h * out_w * 3..(frame + 1) * out_h * out_w * 3];
            frame_out.copy_from_slice(&small.values);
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
