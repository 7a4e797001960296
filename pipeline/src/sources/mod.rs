//! Dataset sources behind one trait. A source lists its episodes in a stable order and loads one at a time.

mod columns;
pub mod hdf5_libero;
mod image_frames;
pub mod lerobot;
pub mod mcap_ros2;
pub mod rlds;
mod ros2_cdr;
mod tf_example;
mod tfrecord;
pub mod video;

use std::path::{Path, PathBuf};

use crate::episode::Episode;
use crate::error::{PipelineError, Result};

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
    /// MCAP: the whole recording is the episode.
    McapFile,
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

pub trait Source: Send + Sync {
    /// One line for logs and the data card, e.g. "LeRobot v2.0 dataset at DIR".
    fn describe(&self) -> String;
    /// Every episode, in the source's stable order.
    fn episodes(&self) -> Result<Vec<EpisodeRef>>;
    /// Loads one episode; `index` becomes its `episode_index` in the shards.
    fn load(&self, episode: &EpisodeRef, index: u32) -> Result<Episode>;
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
        name: "mcap-ros2",
        summary: "a directory of ROS 2 MCAP recordings (one .mcap file per episode) with a topics.toml mapping topics to roles",
        probe: |path| {
            holds_any(path, mcap_ros2::is_mcap)
        },
        open: |path| Ok(Box::new(mcap_ros2::McapRos2::open(path)?)),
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

/// Opens `path` in the format named `format` (`None` or `"auto"`: the first format whose probe accepts
/// it); returns the format's name with the source.
pub fn open_as(path: &Path, format: Option<&str>) -> Result<(&'static str, Box<dyn Source>)> {
    let names = || {
        FORMATS
            .iter()
            .map(|f| f.name)
            .collect::<Vec<_>>()
            .join(", ")
    };
    let chosen = match format.filter(|f| *f != "auto") {
        Some(name) => FORMATS.iter().find(|f| f.name == name).ok_or_else(|| {
            PipelineError::input(
                path,
                None,
                format!("unknown --format '{name}' (known: auto, {})", names()),
            )
        })?,
        None => FORMATS.iter().find(|f| (f.probe)(path)).ok_or_else(|| {
            PipelineError::input(
                path,
                None,
                format!(
                    "not a dataset of any known format ({}); expected a LeRobot directory (with meta/info.json), a LIBERO .hdf5 file or a directory of them",
                    names()
                ),
            )
        })?,
    };
    Ok((chosen.name, (chosen.open)(path)?))
}

/// Opens `path` as whatever source it is (`open_as` with format auto).
pub fn open(path: &Path) -> Result<Box<dyn Source>> {
    open_as(path, None).map(|(_, source)| source)
}
