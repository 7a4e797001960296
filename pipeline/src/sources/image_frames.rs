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
