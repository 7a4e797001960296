//! Dataset sources behind one trait. A source lists its episodes in a stable order and loads one at a time.

mod columns;
pub mod hdf5_libero;
mod image_frames;
pub mod lerobot;
pub mod mcap_recording;
mod opened;
pub mod rlds;
pub mod roles;
mod tfrecord;
pub mod video;

use std::path::{Path, PathBuf};

use crate::episode::CameraFrames;
use crate::error::{PipelineError, Result};

pub use opened::{open, open_as, Opened};
pub use roles::{Defaults, Offered, Role, RoleChoices, Roles};

/// Where one episode lives inside a source.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRef {
    /// Stable identity (relative file, plus the demo name for HDF5), used in errors and the card.
    pub key: String,
    pub path: PathBuf,
    /// Where the source finds the episode inside `path`.
    pub locator: Locator,
}

/// A source's own address of an episode.
#[derive(Debug, Clone, PartialEq)]
pub enum Locator {
    /// LeRobot v2.x: the episode index (its own data file and videos).
    LeRobotEpisode(i64),
    /// LeRobot v3.x: the episode's rows in a shared data file (global `index` range from `from` to `to`,
    /// exclusive) and its span of each shared video file.
    LeRobotRows {
        episode: i64,
        from: i64,
        to: i64,
        videos: Vec<VideoSpan>,
    },
    /// LIBERO HDF5: the demo group under `data/`.
    Hdf5Demo(String),
    /// MCAP: the messages logged from `from_ns` up to `to_ns` (exclusive; `None`: the recording's end).
    McapSpan { from_ns: u64, to_ns: Option<u64> },
    /// RLDS: record `record` of a TFRecord file, its header at byte `offset`.
    TfRecord { record: usize, offset: u64 },
}

/// Where a camera's frames of one episode are in a video file holding many episodes (LeRobot v3).
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpan {
    pub feature: String,
    pub path: PathBuf,
    /// The episode's first frame's time in the file (seconds); row timestamps count from it.
    pub from_timestamp: f64,
}

/// What the driver asks of a source: the streams chosen for each role, and the user's frame rate.
#[derive(Debug, Clone)]
pub struct Request {
    pub roles: Roles,
    /// `--fps`, for sources that record no rate or resample to one.
    pub fps: Option<f32>,
}

impl Request {
    /// The vector streams the state and action roles name, each once, in role order.
    pub fn vector_names(&self) -> Vec<&str> {
        let mut names: Vec<&str> = Vec::new();
        for name in self.roles.state.iter().chain(&self.roles.action) {
            if !names.contains(&name.as_str()) {
                names.push(name);
            }
        }
        names
    }

    /// (role camera name, the source's stream) for the cameras to read, in role-name order.
    pub fn cameras(&self) -> Vec<(&'static str, &str)> {
        let mut cameras = vec![(crate::episode::MAIN_CAMERA, self.roles.main_camera.as_str())];
        if let Some(wrist) = &self.roles.wrist_camera {
            cameras.push((crate::episode::WRIST_CAMERA, wrist.as_str()));
        }
        cameras.sort();
        cameras
    }
}

/// One vector stream of an episode: `frames × dim` values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Vector {
    pub name: String,
    pub values: Vec<f32>,
    pub dim: usize,
}

/// What a source reads for one episode; the driver joins the vectors into state and action, turns the
/// frames upright, applies `--instruction` and validates the result.
#[derive(Debug, Clone)]
pub struct Loaded {
    pub fps: f32,
    pub task_index: u32,
    /// The instruction stream's text (`None` when the request names none).
    pub instruction: Option<String>,
    /// The requested cameras, named by role (`MAIN_CAMERA`, `WRIST_CAMERA`), as stored.
    pub cameras: Vec<CameraFrames>,
    /// Every stream `Request::vector_names` lists.
    pub vectors: Vec<Vector>,
    /// Synthetic sources only: which main-camera pixels really move, `frames × height × width`, as stored.
    pub true_motion: Option<Vec<u8>>,
}

pub trait Source: Send + Sync {
    /// One line for logs and the data card, e.g. "LeRobot v2.0 dataset at DIR".
    fn describe(&self) -> String;
    /// The streams the source holds, for the roles to choose from.
    fn offered(&self) -> Result<Offered>;
    /// The format's default stream per role (what its usual datasets call them).
    fn defaults(&self) -> Defaults;
    /// The instruction of every episode, when the source's own configuration gives one (MCAP's
    /// `instruction_text`); `--instruction` overrides it.
    fn fixed_instruction(&self) -> Option<String> {
        None
    }
    /// Whether the format stores frames upside-down (LIBERO's HDF5 files do); the driver turns them.
    fn stored_upside_down(&self) -> bool {
        false
    }
    /// Every episode, in the source's stable order.
    fn episodes(&self, request: &Request) -> Result<Vec<EpisodeRef>>;
    /// Reads one episode's requested streams.
    fn load(&self, episode: &EpisodeRef, request: &Request) -> Result<Loaded>;
}

/// A dataset format `prep` reads: how it is recognised and opened. `prep run --format NAME` picks one;
/// `auto` (the default) takes the first whose probe accepts the path.
pub struct Format {
    pub name: &'static str,
    pub summary: &'static str,
    /// Whether `path` looks like this format (file names only; reading is `open`'s job).
    pub probe: fn(&Path) -> bool,
    pub open: fn(&Path) -> Result<Box<dyn Source>>,
}

/// The files directly in `root` that `wanted` accepts, sorted by name; none is an error saying what
/// was looked for.
pub(crate) fn files_in(root: &Path, wanted: fn(&Path) -> bool, what: &str) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| PipelineError::io(root, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && wanted(p))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(PipelineError::input(
            root,
            None,
            format!("no {what} files found"),
        ));
    }
    Ok(files)
}

/// Whether the directory `path` holds a file `wanted` accepts (false for anything unreadable: a probe).
fn holds_any(path: &Path, wanted: fn(&Path) -> bool) -> bool {
    std::fs::read_dir(path)
        .map(|entries| entries.flatten().any(|e| wanted(&e.path())))
        .unwrap_or(false)
}

fn is_hdf5(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "hdf5" || e == "h5")
}

/// Every format, in probing order.
pub const FORMATS: &[Format] = &[
    Format {
        name: "lerobot",
        summary: "a LeRobot dataset, v2.x or v3.x (meta/info.json; cameras as images or MP4 video)",
        probe: |path| path.join("meta").join("info.json").is_file(),
        open: |path| Ok(Box::new(lerobot::LeRobot::open(path)?)),
    },
    Format {
        name: "libero-hdf5",
        summary: "LIBERO's original HDF5 files (one .hdf5 file, or a directory of them)",
        probe: |path| {
            (path.is_file() && is_hdf5(path))
                || holds_any(path, is_hdf5)
        },
        open: |path| Ok(Box::new(hdf5_libero::LiberoHdf5::open(path)?)),
    },
    Format {
        name: "mcap",
        summary: "a directory of MCAP recordings (ROS 2 CDR or Foxglove protobuf messages; one episode per file or per marker message), topics mapped to roles by topics.toml or --role",
        probe: |path| holds_any(path, mcap_recording::is_mcap),
        open: |path| Ok(Box::new(mcap_recording::McapRecordings::open(path)?)),
    },
    Format {
        name: "rlds",
        summary: "an RLDS / TFDS dataset: a directory of .tfrecord files, one episode per record (OpenVLA's modified_libero_rlds)",
        probe: |path| {
            holds_any(path, rlds::is_tfrecord)
        },
        open: |path| Ok(Box::new(rlds::Rlds::open(path)?)),
    },
];
