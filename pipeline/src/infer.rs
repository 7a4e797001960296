//! `prep infer depth`: one image through the depth model, written as a colour-mapped PNG, so a user can look
//! at what a checkpoint produces before labelling a dataset with it.

use std::path::Path;

use deltavla_kernels::{Engine, FrameBatch};

use crate::dag::Stage;
use crate::error::{PipelineError, Result};
use crate::stages::depth::DepthStage;

/// What `infer_depth` produced.
#[derive(Debug, Clone)]
pub struct DepthImage {
    pub height: usize,
    pub width: usize,
    /// Relative inverse depth at the image's resolution, row-major.
    pub depth: Vec<f32>,
    pub producer: String,
}

/// Runs the depth model on `image` (PNG) with the weights at `weights` (a checkpoint file or a weights
/// directory as `prep run --weights` takes) and writes a colour-mapped PNG to `out` (near = bright).
pub fn infer_depth(weights: &Path, image: &Path, out: &Path) -> Result<DepthImage> {
    let device = burn::tensor::Device::flex();
    let stage = DepthStage::from_file(weights, device, "burn-flex (CPU)")?;
    let decoded = image::open(image)
        .map_err(|e| PipelineError::input(image, None, format!("cannot decode the image: {e}")))?
        .to_rgb8();
    let (width, height) = (decoded.width() as usize, decoded.height() as usize);
    let pixels = decoded.into_raw();
    let batch = FrameBatch::new("infer depth", 1, height, width, &pixels)?;
    let depth = stage.depth_of(Engine::CpuReference, &batch)?;
    let png = colour_map(&depth, width, height)?;
    crate::atomic::write_atomic(out, &png)?;
    Ok(DepthImage {
        height,
        width,
        depth,
        producer: stage.producer().name,
    })
}

/// Min–max normalised depth through a black → purple → orange → pale-yellow ramp, as PNG bytes.
fn colour_map(depth: &[f32], width: usize, height: usize) -> Result<Vec<u8>> {
    const STOPS: [[f32; 3]; 5] = [
        [0.0, 0.0, 4.0],
        [87.0, 16.0, 110.0],
        [188.0, 55.0, 84.0],
        [249.0, 142.0, 9.0],
        [252.0, 255.0, 164.0],
    ];
    let (lo, hi) = depth
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut rgb = Vec::with_capacity(depth.len() * 3);
    for &v in depth {
        let t = ((v - lo) / span).clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
        let i = (t.floor() as usize).min(STOPS.len() - 2);
        let f = t - i as f32;
        for (low, high) in STOPS[i].iter().zip(&STOPS[i + 1]) {
            rgb.push((low * (1.0 - f) + high * f).round() as u8);
        }
    }
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(
            &rgb,
            width as u32,
            height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| PipelineError::Other(format!("PNG encoding: {e}")))?;
    Ok(bytes)
}

use image::ImageEncoder as _;
