//! Camera frames stored as encoded images (PNG or JPEG bytes per row, as LeRobot's `"dtype": "image"`
//! features are), decoded to one RGB buffer.

use std::path::Path;

use crate::episode::CameraFrames;
use crate::error::{PipelineError, Result};

fn bad(path: &Path, episode: Option<&str>, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, episode, reason)
}

/// Decodes PNG/JPEG frames to one RGB buffer; every frame must have the same size.
pub(crate) fn decode_frames(
    encoded: &[Vec<u8>],
    path: &Path,
    episode: &str,
    camera: &str,
) -> Result<CameraFrames> {
    let mut pixels = Vec::new();
    let mut size: Option<(usize, usize)> = None;
    for (t, bytes) in encoded.iter().enumerate() {
        let image = image::load_from_memory(bytes)
            .map_err(|e| {
                bad(
                    path,
                    Some(episode),
                    format!("{camera} frame {t}: cannot decode image: {e}"),
                )
            })?
            .to_rgb8();
        let this = (image.height() as usize, image.width() as usize);
        match size {
            None => size = Some(this),
            Some(first) if first != this => {
                return Err(bad(
                    path,
                    Some(episode),
                    format!(
                        "{camera} frame {t} is {}×{}, frame 0 is {}×{}",
                        this.0, this.1, first.0, first.1
                    ),
                ))
            }
            _ => {}
        }
        pixels.extend_from_slice(image.as_raw());
    }
    let (height, width) = size.unwrap_or((0, 0));
    Ok(CameraFrames {
        name: camera.to_string(),
        height,
        width,
        pixels,
    })
}

/// Uncompressed pixels as ROS's `sensor_msgs/Image` and Foxglove's `RawImage` store them (`step` bytes per
/// row, rows top to bottom), converted to packed RGB. Encodings: rgb8, bgr8, rgba8, bgra8 (alpha dropped),
/// mono8 (grey repeated).
pub(crate) fn raw_to_rgb(
    encoding: &str,
    pixels: &[u8],
    height: usize,
    width: usize,
    step: usize,
) -> std::result::Result<Vec<u8>, String> {
    let channels = match encoding {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" => 1,
        other => {
            return Err(format!(
                "image encoding '{other}' is not read (rgb8, bgr8, rgba8, bgra8, mono8 are)"
            ))
        }
    };
    let needed = step.saturating_mul(height);
    if height == 0 || width == 0 || step < width * channels || pixels.len() < needed {
        return Err(format!(
            "a {height}×{width} {encoding} image with step {step} needs {} bytes, has {}",
            step.saturating_mul(height),
            pixels.len()
        ));
    }
    let mut rgb = Vec::with_capacity(height * width * 3);
    for row in pixels.chunks(step).take(height) {
        for px in row[..width * channels].chunks_exact(channels) {
            match encoding {
                "rgb8" | "rgba8" => rgb.extend_from_slice(&px[..3]),
                "bgr8" | "bgra8" => rgb.extend_from_slice(&[px[2], px[1], px[0]]),
                _ => rgb.extend_from_slice(&[px[0], px[0], px[0]]),
            }
        }
    }
    Ok(rgb)
}
