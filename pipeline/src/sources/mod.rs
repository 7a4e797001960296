//! Dataset sources behind one trait. A source lists its episodes in a stable order and loads one at a time.

pub mod hdf5_libero;
pub mod lerobot;

use std::path::{Path, PathBuf};

use crate::episode::Episode;
use crate::error::{PipelineError, Result};

/// Where one episode lives inside a source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeRef {
    /// Stable identity (relative file, plus the demo name for HDF5), used in errors and the card.
    pub key: String,
    pub path: PathBuf,
    /// The source's own locator (episode index in LeRobot, demo group name in HDF5).
    pub locator: String,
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
