//! Checks every episode must pass before any stage sees it. Errors name the file, the episode and the frame.

use crate::episode::{Episode, MAIN_CAMERA};
use crate::error::{PipelineError, Result};

pub fn validate_episode(episode: &Episode) -> Result<()> {
    let fail = |reason: String| {
        Err(PipelineError::input(
            &episode.source_path,
            Some(&episode.key),
            reason,
        ))
    };
    if episode.frames == 0 {
        return fail("the episode has no frames".into());
    }
    if episode.instruction.trim().is_empty() {
        return fail("empty language instruction".into());
    }
    if !(episode.fps > 0.0 && episode.fps.is_finite()) {
        return fail(format!("fps must be positive, found {}", episode.fps));
    }
    if episode.camera(MAIN_CAMERA).is_none() {
        return fail(format!("no '{MAIN_CAMERA}' camera"));
    }
    for camera in &episode.cameras {
        if camera.height == 0 || camera.width == 0 {
            return fail(format!("camera {} has zero-sized frames", camera.name));
        }
        if camera.pixels.len() != episode.frames * camera.frame_bytes() {
            return fail(format!(
                "camera {} has {} frames, the actions have {}",
                camera.name,
                camera.pixels.len() / camera.frame_bytes(),
                episode.frames
            ));
        }
    }
    for (what, values, dim) in [
        ("actions", &episode.actions, episode.action_dim),
        ("state", &episode.state, episode.state_dim),
    ] {
        if dim == 0 || values.len() != episode.frames * dim {
            return fail(format!(
                "{what}: {} values for {} frames of dimension {dim}",
                values.len(),
                episode.frames
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return fail(format!(
                "{what} of frame {} contains {}",
                i / dim,
                values[i]
            ));
        }
    }
    if let (Some(mask), Some(main)) = (&episode.true_motion, episode.camera(MAIN_CAMERA)) {
        if mask.len() != episode.frames * main.height * main.width {
            return fail("true motion masks do not match the main camera's frames".into());
        }
    }
    Ok(())
}
