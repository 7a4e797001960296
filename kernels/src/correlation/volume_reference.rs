//! CPU reference of the correlation volume: each support point sampled per channel straight from the
//! definition (clamp, four taps, bilinear weights) and each dot product summed in f64 — nothing shared with
//! the kernel or the plain-Burn path but the offset order.

use super::volume::{support_offsets, CorrelationVolume};

impl CorrelationVolume {
    pub(crate) fn run_reference(&self, maps: &[f32], centres: &[f32], support: &[f32]) -> Vec<f32> {
        let (c, h, w, n, r2) = (
            self.channels,
            self.height,
            self.width,
            self.points,
            self.patch(),
        );
        let offsets = support_offsets(self.radius);
        let mut out = Vec::with_capacity(self.output_len());
        let mut sampled = vec![0f64; r2 * c];
        for m in 0..self.frames() {
            let batch = m / self.frames_per_batch;
            let frame = &maps[m * c * h * w..(m + 1) * c * h * w];
            for q in 0..n {
                let centre = &centres[(m * n + q) * 2..(m * n + q) * 2 + 2];
                for (i, offset) in offsets.iter().enumerate() {
                    let x =
                        (f64::from(centre[0]) + f64::from(offset[0])).clamp(0.0, (w - 1) as f64);
                    let y =
                        (f64::from(centre[1]) + f64::from(offset[1])).clamp(0.0, (h - 1) as f64);
                    let (left, top) = (x.floor() as usize, y.floor() as usize);
                    let (right, bottom) = ((left + 1).min(w - 1), (top + 1).min(h - 1));
                    let (ax, ay) = (x - left as f64, y - top as f64);
                    for channel in 0..c {
                        let plane = &frame[channel * h * w..(channel + 1) * h * w];
                        let at = |row: usize, col: usize| f64::from(plane[row * w + col]);
                        let upper = at(top, left) * (1.0 - ax) + at(top, right) * ax;
                        let lower = at(bottom, left) * (1.0 - ax) + at(bottom, right) * ax;
                        sampled[i * c + channel] = upper * (1.0 - ay) + lower * ay;
                    }
                }
                let patch = &support[(batch * n + q) * c * r2..(batch * n + q + 1) * c * r2];
                for i in 0..r2 {
                    for j in 0..r2 {
                        let dot: f64 = (0..c)
                            .map(|channel| {
                                sampled[i * c + channel] * f64::from(patch[channel * r2 + j])
                            })
                            .sum();
                        out.push(dot as f32);
                    }
                }
            }
        }
        out
    }
}
