//! The reference's offline `CoTrackerPredictor` around [`Cotracker3`]: the video is resized to the model's
//! resolution (bilinear, align_corners=True) and the queries scaled with it, a 6 × 6 support grid of extra
//! queries at frame 0 joins them, the model runs, the support tracks are dropped, visibility is thresholded
//! at 0.9, each query's own frame is set to the query point (visible), and the tracks are scaled back.
//!
//! # Shapes
//! - video `[B, T, 3, H, W]` (0..255), queries `[B, N, 3]` `(t, x, y)` in its pixels → tracks `[B, T, N, 2]`
//!   in the same pixels, visible `[B, T, N]`, and the model's raw visibility of all `N + 36` points.

use burn::prelude::*;

use crate::cotracker3::Cotracker3;
use crate::resample::bilinear_align_corners;

/// Side of the support grid the predictor adds (`support_grid_size`).
pub const SUPPORT_GRID: usize = 6;
/// Refinement iterations the predictor runs.
pub const PREDICTOR_ITERS: usize = 6;
/// Visibility above this is "visible".
pub const VISIBILITY_THRESHOLD: f32 = 0.9;

/// `torch.linspace(start, end, steps)` in f32 as ATen computes it: the first half from `start`, the second
/// half back from `end`.
fn linspace(start: f32, end: f32, steps: usize) -> Vec<f32> {
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    let halfway = steps / 2;
    (0..steps)
        .map(|i| {
            if i < halfway {
                start + step * i as f32
            } else {
                end - step * (steps - i - 1) as f32
            }
        })
        .collect()
}

/// `get_points_on_a_grid(size, (height, width))`: a `size × size` grid, row-major, `(x, y)` pairs, a margin
/// of `width / 64` from every border.
pub fn points_on_a_grid(size: usize, height: usize, width: usize) -> Vec<[f32; 2]> {
    let (h, w) = (height as f64, width as f64);
    if size == 1 {
        return vec![[(w / 2.0) as f32, (h / 2.0) as f32]];
    }
    // As the reference writes it, around the centre (h/2, w/2), in double.
    let margin = w / 64.0;
    let (cy, cx) = (h / 2.0, w / 2.0);
    let ys = linspace(
        (margin - h / 2.0 + cy) as f32,
        (h / 2.0 + cy - margin) as f32,
        size,
    );
    let xs = linspace(
        (margin - w / 2.0 + cx) as f32,
        (w / 2.0 + cx - margin) as f32,
        size,
    );
    ys.iter()
        .flat_map(|&y| xs.iter().map(move |&x| [x, y]))
        .collect()
}

/// The predictor's answer.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// `[B, T, N, 2]` in the input video's pixels.
    pub tracks: Vec<f32>,
    /// `[B, T, N]`.
    pub visible: Vec<bool>,
    /// The model's visibility of every point, support grid included: `[B, T, N + 36]`.
    pub raw_visibility: Vec<f32>,
    pub shape: [usize; 3],
}

impl Cotracker3 {
    /// Runs the offline predictor on `video` for `queries` (`[B, N, 3]` on the host).
    pub fn predict(
        &self,
        video: Tensor<5>,
        queries: &[f32],
        batch: usize,
    ) -> Result<Prediction, burn::tensor::DataError> {
        let [b, t, c, h, w] = video.dims();
        assert_eq!(b, batch, "video and queries disagree on the batch size");
        let encoded = self.encode(self.resize_for_model(video.reshape([b * t, c, h, w])));
        self.predict_encoded(encoded, b, t, [h, w], queries)
    }

    /// Frames `[F, 3, H, W]` resized to the model's resolution as the predictor does (bilinear,
    /// align_corners=True).
    pub fn resize_for_model(&self, frames: Tensor<4>) -> Tensor<4> {
        let [model_h, model_w] = self.model_resolution();
        bilinear_align_corners(frames, model_h, model_w)
    }

    /// The predictor on `b` clips of `t` frames already resized ([`Cotracker3::resize_for_model`]) and
    /// encoded ([`Cotracker3::encode`]); `size` is the original `[H, W]` the queries and tracks are in.
    pub fn predict_encoded(
        &self,
        encoded: crate::cotracker3::Encoded,
        b: usize,
        t: usize,
        [h, w]: [usize; 2],
        queries: &[f32],
    ) -> Result<Prediction, burn::tensor::DataError> {
        let n = queries.len() / (3 * b.max(1));
        let [model_h, model_w] = self.model_resolution();
        let device = encoded.features.device();
        // Query scaling and back, as the reference: the factors in double, applied in f32.
        let (to_x, to_y) = (
            ((model_w - 1) as f64 / (w - 1).max(1) as f64) as f32,
            ((model_h - 1) as f64 / (h - 1).max(1) as f64) as f32,
        );
        let (from_x, from_y) = (
            ((w - 1) as f64 / (model_w - 1).max(1) as f64) as f32,
            ((h - 1) as f64 / (model_h - 1).max(1) as f64) as f32,
        );
        let support = points_on_a_grid(SUPPORT_GRID, model_h, model_w);
        let all = n + support.len();
        let mut scaled = Vec::with_capacity(b * all * 3);
        for q in queries.chunks_exact(3).collect::<Vec<_>>().chunks(n.max(1)) {
            for point in q {
                scaled.extend([point[0], point[1] * to_x, point[2] * to_y]);
            }
            for p in &support {
                scaled.extend([0.0, p[0], p[1]]);
            }
        }
        let query_tensor =
            Tensor::<3>::from_data(TensorData::new(scaled.clone(), [b, all, 3]), &device);
        let (coords, visibility, _) =
            self.track_encoded(encoded, b, t, query_tensor, PREDICTOR_ITERS);
        let coords = coords.into_data().try_into_vec::<f32>()?;
        let raw_visibility = visibility.into_data().try_into_vec::<f32>()?;

        let mut tracks = vec![0f32; b * t * n * 2];
        let mut visible = vec![false; b * t * n];
        for bi in 0..b {
            for ti in 0..t {
                for ni in 0..n {
                    let from = (bi * t + ti) * all + ni;
                    let to = (bi * t + ti) * n + ni;
                    tracks[2 * to] = coords[2 * from];
                    tracks[2 * to + 1] = coords[2 * from + 1];
                    visible[to] = raw_visibility[from] > VISIBILITY_THRESHOLD;
                }
            }
            // Each query's own frame is the query point, visible.
            for ni in 0..n {
                let q = &scaled[(bi * all + ni) * 3..(bi * all + ni) * 3 + 3];
                let frame = q[0] as usize;
                if frame < t {
                    let to = (bi * t + frame) * n + ni;
                    tracks[2 * to] = q[1];
                    tracks[2 * to + 1] = q[2];
                    visible[to] = true;
                }
            }
        }
        for xy in tracks.chunks_exact_mut(2) {
            xy[0] *= from_x;
            xy[1] *= from_y;
        }
        Ok(Prediction {
            tracks,
            visible,
            raw_visibility,
            shape: [b, t, n],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_meets_both_ends_and_grids_keep_a_margin() {
        let v = linspace(1.5, 62.5, 6);
        assert_eq!(v[0], 1.5);
        assert_eq!(v[5], 62.5);
        let grid = points_on_a_grid(3, 64, 128);
        assert_eq!(grid.len(), 9);
        assert_eq!(grid[0], [2.0, 2.0]);
        assert_eq!(grid[8], [126.0, 62.0]);
        assert_eq!(grid[1][1], grid[0][1], "row-major: x varies first");
    }
}
