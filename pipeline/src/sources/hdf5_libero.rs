//! The original LIBERO HDF5 files: `data/demo_<i>/{actions, obs/{agentview_rgb, eye_in_hand_rgb, ee_states,
//! gripper_states, ...}}` with the instruction in the JSON attribute `problem_info` of `data`. Frames are
//! stored upside-down and are rotated to the canonical orientation here. Demos are ordered numerically
//! (demo_10 after demo_9), files by name.

use std::path::{Path, PathBuf};

use super::{EpisodeRef, Locator, Source};
use crate::episode::{CameraFrames, Episode, MAIN_CAMERA, WRIST_CAMERA};
use crate::error::{PipelineError, Result};
use crate::orientation::{rotate_180, rotate_180_plane};

/// LIBERO records at 20 Hz; the HDF5 files do not say so themselves.
pub const LIBERO_FPS: f32 = 20.0;

pub struct LiberoHdf5 {
    root: PathBuf,
    files: Vec<PathBuf>,
}

fn bad(path: &Path, episode: Option<&str>, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, episode, reason)
}

fn h5<'a>(path: &'a Path, episode: Option<&str>) -> impl Fn(hdf5::Error) -> PipelineError + 'a {
    let episode = episode.map(str::to_string);
    move |e| bad(path, episode.as_deref(), format!("HDF5: {e}"))
}

/// `demo_12` → 12; other names sort after all demos.
fn demo_number(name: &str) -> Option<u64> {
    name.strip_prefix("demo_").and_then(|n| n.parse().ok())
}

impl LiberoHdf5 {
    pub fn open(path: &Path) -> Result<Self> {
        let mut files = if path.is_file() {
            vec![path.to_path_buf()]
        } else {
            let entries = std::fs::read_dir(path).map_err(|e| PipelineError::io(path, e))?;
            let mut files = Vec::new();
            for entry in entries {
                let p = entry.map_err(|e| PipelineError::io(path, e))?.path();
                if p.extension().is_some_and(|e| e == "hdf5" || e == "h5") {
                    files.push(p);
                }
            }
            files
        };
        files.sort();
        if files.is_empty() {
            return Err(bad(path, None, "no .hdf5 files found"));
        }
        Ok(LiberoHdf5 {
            root: if path.is_file() {
                path.parent().unwrap_or(Path::new(".")).to_path_buf()
            } else {
                path.to_path_buf()
            },
            files,
        })
    }
}

fn instruction(path: &Path, data: &hdf5::Group) -> Result<String> {
    let attribute = data.attr("problem_info").map_err(|e| {
        bad(
            path,
            None,
            format!("data/ has no 'problem_info' attribute: {e}"),
        )
    })?;
    let text: String = if let Ok(v) = attribute.read_scalar::<hdf5::types::VarLenUnicode>() {
        v.as_str().to_string()
    } else if let Ok(v) = attribute.read_scalar::<hdf5::types::VarLenAscii>() {
        v.as_str().to_string()
    } else {
        return Err(bad(path, None, "problem_info is not a string attribute"));
    };
    let json: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| bad(path, None, format!("problem_info is not JSON: {e}")))?;
    json["language_instruction"]
        .as_str()
        .map(|s| s.trim().to_string())
        .ok_or_else(|| bad(path, None, "problem_info has no language_instruction"))
}

fn read_u8_frames(
    path: &Path,
    key: &str,
    group: &hdf5::Group,
    name: &str,
    camera: &str,
) -> Result<CameraFrames> {
    let ds = group
        .dataset(name)
        .map_err(|e| bad(path, Some(key), format!("missing obs/{name}: {e}")))?;
    let shape = ds.shape();
    if shape.len() != 4 || shape[3] != 3 {
        return Err(bad(
            path,
            Some(key),
            format!("obs/{name} has shape {shape:?}, expected [T, H, W, 3]"),
        ));
    }
    let mut pixels: Vec<u8> = ds.read_raw().map_err(h5(path, Some(key)))?;
    rotate_180(&mut pixels, shape[1], shape[2]);
    Ok(CameraFrames {
        name: camera.to_string(),
        height: shape[1],
        width: shape[2],
        pixels,
    })
}

fn read_matrix(
    path: &Path,
    key: &str,
    group: &hdf5::Group,
    name: &str,
) -> Result<(Vec<f32>, usize, usize)> {
    let ds = group
        .dataset(name)
        .map_err(|e| bad(path, Some(key), format!("missing {name}: {e}")))?;
    let shape = ds.shape();
    if shape.len() != 2 {
        return Err(bad(
            path,
            Some(key),
            format!("{name} has shape {shape:?}, expected [T, D]"),
        ));
    }
    let values: Vec<f64> = ds.read_raw().map_err(h5(path, Some(key)))?;
    Ok((
        values.into_iter().map(|v| v as f32).collect(),
        shape[0],
        shape[1],
    ))
}

impl Source for LiberoHdf5 {
    fn describe(&self) -> String {
        format!(
            "LIBERO HDF5 files ({}) in {}",
            self.files.len(),
            self.root.display()
        )
    }

    fn episodes(&self) -> Result<Vec<EpisodeRef>> {
        let mut refs = Vec::new();
        for path in &self.files {
            let file = hdf5::File::open(path)
                .map_err(|e| bad(path, None, format!("not a readable HDF5 file: {e}")))?;
            let data = file
                .group("data")
                .map_err(|e| bad(path, None, format!("no 'data' group: {e}")))?;
            let mut demos = data.member_names().map_err(h5(path, None))?;
            demos.retain(|n| demo_number(n).is_some());
            demos.sort_by_key(|n| demo_number(n));
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            refs.extend(demos.into_iter().map(|demo| EpisodeRef {
                key: format!("{name}#{demo}"),
                path: path.clone(),
                locator: Locator::Hdf5Demo(demo),
            }));
        }
        Ok(refs)
    }

    fn load(&self, episode: &EpisodeRef, index: u32) -> Result<Episode> {
        let path = &episode.path;
        let key = episode.key.as_str();
        let file = hdf5::File::open(path)
            .map_err(|e| bad(path, None, format!("not a readable HDF5 file: {e}")))?;
        let data = file.group("data").map_err(h5(path, None))?;
        let instruction = instruction(path, &data)?;
        let Locator::Hdf5Demo(demo) = &episode.locator else {
            return Err(bad(path, Some(key), "not an HDF5 demo locator"));
        };
        let demo = data.group(demo).map_err(h5(path, Some(key)))?;
        let obs = demo
            .group("obs")
            .map_err(|e| bad(path, Some(key), format!("no obs group: {e}")))?;
        let mut cameras = vec![read_u8_frames(
            path,
            key,
            &obs,
            "agentview_rgb",
            MAIN_CAMERA,
        )?];
        if obs.link_exists("eye_in_hand_rgb") {
            cameras.push(read_u8_frames(
                path,
                key,
                &obs,
                "eye_in_hand_rgb",
                WRIST_CAMERA,
            )?);
        }
        cameras.sort_by(|a, b| a.name.cmp(&b.name));
        let (actions, frames, action_dim) = read_matrix(path, key, &demo, "actions")?;
        // State as LeRobot's LIBERO copy defines it: end-effector pose (6) + gripper (2).
        let (ee, ee_rows, ee_dim) = read_matrix(path, key, &obs, "ee_states")?;
        let (grip, grip_rows, grip_dim) = read_matrix(path, key, &obs, "gripper_states")?;
        if ee_rows != frames || grip_rows != frames {
            return Err(bad(
                path,
                Some(key),
                format!(
                    "actions have {frames} rows, ee_states {ee_rows}, gripper_states {grip_rows}"
                ),
            ));
        }
        let state_dim = ee_dim + grip_dim;
        let mut state = Vec::with_capacity(frames * state_dim);
        for t in 0..frames {
            state.extend_from_slice(&ee[t * ee_dim..(t + 1) * ee_dim]);
            state.extend_from_slice(&grip[t * grip_dim..(t + 1) * grip_dim]);
        }
        let true_motion = if obs.link_exists("true_motion") {
            let ds = obs.dataset("true_motion").map_err(h5(path, Some(key)))?;
            let shape = ds.shape();
            let mut mask: Vec<u8> = ds.read_raw().map_err(h5(path, Some(key)))?;
            if shape.len() != 3 {
                return Err(bad(path, Some(key), "obs/true_motion must be [T, H, W]"));
            }
            rotate_180_plane(&mut mask, shape[1], shape[2]);
            Some(mask)
        } else {
            None
        };
        let episode = Episode {
            index,
            key: key.to_string(),
            source_path: path.clone(),
            task_index: 0,
            instruction,
            fps: LIBERO_FPS,
            frames,
            cameras,
            actions,
            action_dim,
            state,
            state_dim,
            true_motion,
        };
        crate::validate::validate_episode(&episode)?;
        Ok(episode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demos_sort_numerically() {
        let mut names = vec!["demo_10", "demo_9", "demo_0", "demo_1"];
        names.sort_by_key(|n| demo_number(n));
        assert_eq!(names, vec!["demo_0", "demo_1", "demo_9", "demo_10"]);
    }
}
