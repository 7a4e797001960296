//! CPU reference of the CoTracker preprocessing: the two-tap bilinear interpolation in f32, rows weighting
//! the column-interpolated values, then the value-range map.

use super::cotracker::{CotrackerPreprocess, ValueRange};
use crate::error::Result;
use crate::frames::FrameBatch;
use crate::planar::PlanarBatch;

impl CotrackerPreprocess {
    pub(crate) fn run_reference(&self, batch: &FrameBatch<'_>) -> Result<PlanarBatch> {
        let (rows, cols) = self.tables(batch)?;
        let mut out = PlanarBatch::zeros(batch.frames, 3, self.height, self.width);
        for frame in 0..batch.frames {
            for c in 0..3 {
                for oy in 0..self.height {
                    for ox in 0..self.width {
                        let value: f32 = rows
                            .row(oy)
                            .map(|(y, wy)| {
                                wy * cols
                                    .row(ox)
                                    .map(|(x, wx)| wx * f32::from(batch.at(frame, y, x, c)))
                                    .sum::<f32>()
                            })
                            .sum();
                        let offset = out.offset(frame, c, oy, ox);
                        out.data[offset] = match self.range {
                            ValueRange::Raw255 => value,
                            ValueRange::SignedUnit => 2.0 * (value / 255.0) - 1.0,
                        };
                    }
                }
            }
        }
        Ok(out)
    }
}
