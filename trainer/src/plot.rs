//! `losses.png`: one panel per stage with its loss curve (min–max scaled), drawn without a plotting crate.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::error::{Result, TrainError};

const WIDTH: u32 = 640;
const PANEL: u32 = 200;
const STAGES: [(&str, [u8; 3]); 3] = [
    ("pwke", [200, 60, 40]),
    ("lwvq", [40, 120, 200]),
    ("policy", [40, 160, 70]),
];

fn line(image: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), color: Rgb<u8>) {
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for i in 0..=steps {
        let u = i as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * u, y0 + (y1 - y0) * u);
        if x >= 0.0 && y >= 0.0 && (x as u32) < image.width() && (y as u32) < image.height() {
            image.put_pixel(x as u32, y as u32, color);
        }
    }
}

pub fn plot_losses(log_dir: &Path) -> Result<()> {
    let mut image = RgbImage::from_pixel(WIDTH, PANEL * STAGES.len() as u32, Rgb([255, 255, 255]));
    for (panel, (stage, color)) in STAGES.iter().enumerate() {
        let top = panel as f64 * f64::from(PANEL);
        let frame = Rgb([200, 200, 200]);
        line(
            &mut image,
            (0.0, top + f64::from(PANEL) - 1.0),
            (f64::from(WIDTH) - 1.0, top + f64::from(PANEL) - 1.0),
            frame,
        );
        let values: Vec<f64> = crate::phase::read_losses(&log_dir.join(format!("{stage}.jsonl")))
            .into_iter()
            .filter(|v| v.is_finite())
            .collect();
        if values.len() < 2 {
            continue;
        }
        let (lo, hi) = values
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        let span = (hi - lo).max(1e-12);
        let point = |i: usize, v: f64| {
            let x = 10.0 + (f64::from(WIDTH) - 20.0) * i as f64 / (values.len() - 1) as f64;
            let y = top + 10.0 + (f64::from(PANEL) - 20.0) * (1.0 - (v - lo) / span);
            (x, y)
        };
        for i in 1..values.len() {
            line(
                &mut image,
                point(i - 1, values[i - 1]),
                point(i, values[i]),
                Rgb(*color),
            );
        }
    }
    let path = log_dir.join("losses.png");
    image
        .save(&path)
        .map_err(|e| TrainError::shards(&path, format!("cannot write the plot: {e}")))
}
