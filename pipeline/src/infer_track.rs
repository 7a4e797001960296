//! `prep infer track`: one clip (PNG frames) through CoTracker3's offline predictor, with grid queries on the
//! first frame; the tracks are drawn over the first frame (start → end, green where the point is visible
//! in the last frame, red where not) and written as a PNG, to look at what a checkpoint produces.

use std::path::Path;

use burn::prelude::*;
use deltavla_models::load_cotracker3;

use crate::atomic::write_atomic;
use crate::error::{PipelineError, Result};

/// What `infer_track` produced.
#[derive(Debug, Clone)]
pub struct TrackImage {
    pub height: usize,
    pub width: usize,
    pub points: usize,
    /// Points visible in the last frame.
    pub visible_at_end: usize,
    /// Mean displacement from the first to the last frame, pixels.
    pub mean_displacement: f32,
    pub weights: String,
}

/// Tracks a `grid_step`-spaced grid of points from `frames[0]` through `frames` with the CoTracker3 weights in
/// `weights` (a directory as `prep run --weights` takes), and draws them over the first frame into `out`.
pub fn infer_track(
    weights: &Path,
    frames: &[std::path::PathBuf],
    grid_step: usize,
    out: &Path,
) -> Result<TrackImage> {
    if frames.len() < 2 {
        return Err(PipelineError::Other(
            "prep infer track needs at least two frames (--frames A.png B.png …)".into(),
        ));
    }
    if grid_step == 0 {
        return Err(PipelineError::Other("--grid-step must be positive".into()));
    }
    let device = Device::flex();
    let located = load_cotracker3(weights, &device)
        .map_err(|e| PipelineError::input(weights, None, e.to_string()))?
        .ok_or_else(|| {
            PipelineError::input(
                weights,
                None,
                "holds no CoTracker3 weights (scaled_offline.pth, baseline_offline.pth, their .safetensors, or cotracker3.json)",
            )
        })?;
    let mut pixels = Vec::new();
    let mut size = None;
    let mut first = Vec::new();
    for path in frames {
        let image = image::open(path)
            .map_err(|e| PipelineError::input(path, None, format!("cannot decode the image: {e}")))?
            .to_rgb8();
        let (w, h) = (image.width() as usize, image.height() as usize);
        if *size.get_or_insert((h, w)) != (h, w) {
            return Err(PipelineError::input(
                path,
                None,
                format!(
                    "is {w}×{h}, but the first frame is {}×{}",
                    size.map_or(0, |s| s.1),
                    size.map_or(0, |s| s.0)
                ),
            ));
        }
        let raw = image.into_raw();
        if first.is_empty() {
            first = raw.clone();
        }
        // HWC u8 → CHW f32 (0..255), as the predictor takes its video.
        for c in 0..3 {
            pixels.extend(raw.iter().skip(c).step_by(3).map(|&v| f32::from(v)));
        }
    }
    let (h, w) = size.unwrap_or((0, 0));
    let t = frames.len();
    let half = grid_step as f32 / 2.0;
    let queries: Vec<f32> = (0..h / grid_step)
        .flat_map(|gy| {
            (0..w / grid_step).flat_map(move |gx| {
                [
                    0.0,
                    (gx * grid_step) as f32 + half,
                    (gy * grid_step) as f32 + half,
                ]
            })
        })
        .collect();
    let n = queries.len() / 3;
    let video = Tensor::<5>::from_data(TensorData::new(pixels, [1, t, 3, h, w]), &device);
    let prediction = located
        .model
        .predict(video, &queries, 1)
        .map_err(|e| PipelineError::Other(format!("CoTracker3 output readback: {e:?}")))?;
    let mut canvas = first;
    let (mut visible_at_end, mut moved) = (0, 0f32);
    for i in 0..n {
        let (x0, y0) = (queries[3 * i + 1], queries[3 * i + 2]);
        let end = (t - 1) * n + i;
        let (x1, y1) = (prediction.tracks[2 * end], prediction.tracks[2 * end + 1]);
        let visible = prediction.visible[end];
        visible_at_end += usize::from(visible);
        moved += ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        let colour = if visible {
            [40, 220, 60]
        } else {
            [230, 40, 40]
        };
        draw_line(&mut canvas, w, h, (x0, y0), (x1, y1), colour);
        draw_dot(&mut canvas, w, h, (x1, y1), colour);
    }
    let mut png = Vec::new();
    {
        use image::ImageEncoder as _;
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(&canvas, w as u32, h as u32, image::ExtendedColorType::Rgb8)
            .map_err(|e| PipelineError::Other(format!("PNG encoding: {e}")))?;
    }
    write_atomic(out, &png)?;
    Ok(TrackImage {
        height: h,
        width: w,
        points: n,
        visible_at_end,
        mean_displacement: moved / n.max(1) as f32,
        weights: located.file_name,
    })
}

fn put(canvas: &mut [u8], w: usize, h: usize, x: i64, y: i64, colour: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
        let at = (y as usize * w + x as usize) * 3;
        canvas[at..at + 3].copy_from_slice(&colour);
    }
}

/// A straight line, one pixel per step along its longer axis.
fn draw_line(canvas: &mut [u8], w: usize, h: usize, a: (f32, f32), b: (f32, f32), colour: [u8; 3]) {
    let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as usize;
    for s in 0..=steps {
        let f = s as f32 / steps as f32;
        let (x, y) = (a.0 + (b.0 - a.0) * f, a.1 + (b.1 - a.1) * f);
        put(canvas, w, h, x.round() as i64, y.round() as i64, colour);
    }
}

fn draw_dot(canvas: &mut [u8], w: usize, h: usize, at: (f32, f32), colour: [u8; 3]) {
    let (cx, cy) = (at.0.round() as i64, at.1.round() as i64);
    for dy in -1..=1 {
        for dx in -1..=1 {
            put(canvas, w, h, cx + dx, cy + dy, colour);
        }
    }
}
