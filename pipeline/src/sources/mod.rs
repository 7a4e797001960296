//! Dataset sources behind one trait. A source lists its episodes in a stable order and loads one at a time.

mod columns;
pub mod hdf5_libero;
mod image_frames;
pub mod lerobot;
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

/// Opens `path` as whatever source it is: a LeRobot dataset (has `meta/info.json`), an HDF5 file, or a
/// directory of LIBERO HDF5 files.
pub fn open(path: &Path) -> Result<Box<dyn Source>> {
    if path.join("meta").join("info.json").is_file() {
        return Ok(Box::new(lerobot::LeRobot::open(path)?));
    }
    let is_hdf5 = |p: &Path| p.extension().is_some_and(|e| e == "hdf5" || e == "h5");
    if path.is_file() && is_hdf5(path) {
        return Ok(Box::new(hdf5_libero::LiberoHdf5::open(path)?));
    }
    if path.is_dir() {
        return Ok(Box::new(hdf5_libero::LiberoHdf5::open(path)?));
    }
    Err(PipelineError::input(
        path,
        None,
        "not a dataset: expected a LeRobot directory (with meta/info.json), a LIBERO .hdf5 file or a directory of them",
    ))
}
