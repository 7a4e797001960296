//! The original LIBERO HDF5 files: `data/demo_<i>/{actions, obs/{agentview_rgb, eye_in_hand_rgb, ee_states,
//! gripper_states, ...}}` with the instruction in the JSON attribute `problem_info` of `data`. Frames are
//! stored upside-down (the driver turns them upright). Demos are ordered numerically (demo_10 after
//! demo_9), files by name. Streams are named as the datasets are: `actions` (the demo's), and the `obs/`
//! datasets by their own names (`agentview_rgb`, `ee_states`, …); state defaults to
//! `ee_states+gripper_states`, as LeRobot's LIBERO copy defines it.

use std::path::{Path, PathBuf};

use super::{Defaults, EpisodeRef, Loaded, Locator, Offered, Request, Role, Source, Vector};
use crate::episode::CameraFrames;
use crate::error::{PipelineError, Result};

/// LIBERO records at 20 Hz; the HDF5 files do not say so themselves.
pub const LIBERO_FPS: f32 = 20.0;

/// The demo's action dataset (the other vector streams live under `obs/`).
const ACTIONS: &str = "actions";
/// The instruction: `language_instruction` in the JSON attribute `problem_info` of `data`.
const PROBLEM_INFO: &str = "problem_info";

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

/// The file's `data` group (it keeps the file open).
fn open_data(path: &Path) -> Result<hdf5::Group> {
    let file = hdf5::File::open(path)
        .map_err(|e| bad(path, None, format!("not a readable HDF5 file: {e}")))?;
    file.group("data")
        .map_err(|e| bad(path, None, format!("no 'data' group: {e}")))
}

/// The `demo_<i>` groups under `data/`, in numeric order.
fn demo_names(path: &Path, data: &hdf5::Group) -> Result<Vec<String>> {
    let mut demos = data.member_names().map_err(h5(path, None))?;
    demos.retain(|n| demo_number(n).is_some());
    demos.sort_by_key(|n| demo_number(n));
    Ok(demos)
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
    let pixels: Vec<u8> = ds.read_raw().map_err(h5(path, Some(key)))?;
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

    fn offered(&self) -> Result<Offered> {
        // The first demo of the first file stands for all; a later demo lacking a stream fails its load.
        let path = &self.files[0];
        let data = open_data(path)?;
        let first = demo_names(path, &data)?
            .into_iter()
            .next()
            .ok_or_else(|| bad(path, None, "no demo_<i> groups under data/"))?;
        let demo = data.group(&first).map_err(h5(path, Some(&first)))?;
        let mut offered = Offered {
            texts: vec![PROBLEM_INFO.to_string()],
            ..Default::default()
        };
        if demo.link_exists(ACTIONS) {
            offered.vectors.push(ACTIONS.to_string());
        }
        if let Ok(obs) = demo.group("obs") {
            for name in obs.member_names().map_err(h5(path, Some(&first)))? {
                match obs.dataset(&name).map(|d| d.shape().len()) {
                    Ok(4) => offered.cameras.push(name),
                    Ok(2) => offered.vectors.push(name),
                    _ => {}
                }
            }
        }
        offered.cameras.sort();
        offered.vectors.sort();
        Ok(offered)
    }

    fn defaults(&self) -> Defaults {
        vec![
            (Role::MainCamera, vec!["agentview_rgb".into()]),
            (Role::WristCamera, vec!["eye_in_hand_rgb".into()]),
            (Role::State, vec!["ee_states+gripper_states".into()]),
            (Role::Action, vec![ACTIONS.into()]),
            (Role::Instruction, vec![PROBLEM_INFO.into()]),
        ]
    }

    fn stored_upside_down(&self) -> bool {
        true
    }

    fn episodes(&self, _request: &Request) -> Result<Vec<EpisodeRef>> {
        let mut refs = Vec::new();
        for path in &self.files {
            let data = open_data(path)?;
            let demos = demo_names(path, &data)?;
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

    fn load(&self, episode: &EpisodeRef, request: &Request) -> Result<Loaded> {
        let path = &episode.path;
        let key = episode.key.as_str();
        let data = open_data(path)?;
        let instruction = match &request.roles.instruction {
            Some(_) => Some(instruction(path, &data)?),
            None => None,
        };
        let Locator::Hdf5Demo(demo) = &episode.locator else {
            return Err(bad(path, Some(key), "not an HDF5 demo locator"));
        };
        let demo = data.group(demo).map_err(h5(path, Some(key)))?;
        let obs = demo
            .group("obs")
            .map_err(|e| bad(path, Some(key), format!("no obs group: {e}")))?;
        let mut cameras = Vec::new();
        for (role, name) in request.cameras() {
            cameras.push(read_u8_frames(path, key, &obs, name, role)?);
        }
        let mut vectors = Vec::new();
        for name in request.vector_names() {
            let group = if name == ACTIONS { &demo } else { &obs };
            let (values, _, dim) = read_matrix(path, key, group, name)?;
            vectors.push(Vector {
                name: name.to_string(),
                values,
                dim,
            });
        }
        let true_motion = if obs.link_exists("true_motion") {
            let ds = obs.dataset("true_motion").map_err(h5(path, Some(key)))?;
            if ds.shape().len() != 3 {
                return Err(bad(path, Some(key), "obs/true_motion must be [T, H, W]"));
            }
            Some(ds.read_raw().map_err(h5(path, Some(key)))?)
        } else {
            None
        };
        Ok(Loaded {
            fps: LIBERO_FPS,
            task_index: 0,
            instruction,
            cameras,
            vectors,
            true_motion,
        })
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
