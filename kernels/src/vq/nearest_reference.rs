//! CPU reference of the nearest-code search: direct squared differences in f64 (not the norm expansion the
//! kernel uses), lowest index on ties.

use super::nearest::{Nearest, VqNearest};

impl VqNearest {
    pub(crate) fn run_reference(
        &self,
        z: &[f32],
        codebook: &[f32],
        with_distances: bool,
    ) -> Nearest {
        let d = self.dim;
        let mut out = Nearest {
            indices: Vec::with_capacity(self.rows),
            quantized: Vec::with_capacity(self.rows * d),
            squared_error: Vec::with_capacity(self.rows),
            distances: with_distances.then(|| Vec::with_capacity(self.rows * self.codes)),
        };
        for i in 0..self.rows {
            let row = &z[i * d..(i + 1) * d];
            let (mut best, mut best_distance) = (0usize, f64::INFINITY);
            for k in 0..self.codes {
                let code = &codebook[k * d..(k + 1) * d];
                let distance: f64 = row
                    .iter()
                    .zip(code)
                    .map(|(&a, &b)| (f64::from(a) - f64::from(b)).powi(2))
                    .sum();
                if let Some(all) = out.distances.as_mut() {
                    all.push(distance as f32);
                }
                if distance < best_distance {
                    best_distance = distance;
                    best = k;
                }
            }
            out.indices.push(best as u32);
            out.quantized
                .extend_from_slice(&codebook[best * d..(best + 1) * d]);
            out.squared_error.push(best_distance as f32);
        }
        out
    }
}
