//! CPU reference of the Depth-Anything V2 preprocessing, written as OpenCV computes it: the image is scaled to
//! [0, 1] in f64, resized by a horizontal then a vertical cubic pass in f64 (coefficients in f32, as OpenCV
//! stores them), normalised in f64 and only then cast to f32.

use super::depth_anything::DepthAnythingPreprocess;
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::planar::PlanarBatch;

impl DepthAnythingPreprocess {
    pub(crate) fn run_reference(&self, batch: &FrameBatch<'_>) -> Result<PlanarBatch> {
        let (rows, cols) = self.tables(batch)?;
        let (out_h, out_w) = (rows.output_len, cols.output_len);
        let mut out = PlanarBatch::zeros(batch.frames, 3, out_h, out_w);
        let mut horizontal = vec![0f64; batch.height * out_w];
        for frame in 0..batch.frames {
            for channel in 0..3 {
                for y in 0..batch.height {
                    for ox in 0..out_w {
                        horizontal[y * out_w + ox] = cols
                            .row(ox)
                            .map(|(x, w)| {
                                f64::from(w) * (f64::from(batch.at(frame, y, x, channel)) / 255.0)
                            })
                            .sum();
                    }
                }
                for oy in 0..out_h {
                    for ox in 0..out_w {
                        let value: f64 = rows
                            .row(oy)
                            .map(|(y, w)| f64::from(w) * horizontal[y * out_w + ox])
                            .sum();
                        let offset = out.offset(frame, channel, oy, ox);
                        out.data[offset] =
                            ((value - self.mean[channel]) / self.std[channel]) as f32;
                    }
                }
            }
        }
        Ok(out)
    }
}
