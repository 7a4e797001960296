//! The in-memory form of one demonstration, whatever source it came from.

use std::path::PathBuf;

/// One camera's frames: `frames × height × width × 3` RGB u8, upright (see `orientation`).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrames {
    /// Canonical camera name (`agentview`, `wrist`) or the source's own name when it is not a known one.
    pub name: String,
    pub height: usize,
    pub width: usize,
    pub pixels: Vec<u8>,
}

impl CameraFrames {
    pub fn frame_bytes(&self) -> usize {
        self.height * self.width * 3
    }

    pub fn frame_count(&self) -> usize {
        self.pixels
            .len()
            .checked_div(self.frame_bytes())
            .unwrap_or(0)
    }

    pub fn frame(&self, t: usize) -> &[u8] {
        let n = self.frame_bytes();
        &self.pixels[t * n..(t + 1) * n]
    }
}

/// A demonstration with everything the shards need.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Position of the episode in the source's stable order (the shards' `episode_index`).
    pub index: u32,
    /// Stable identity within the source, e.g. `data/chunk-000/episode_000003.parquet` or `task.hdf5#demo_3`.
    pub key: String,
    /// The file the episode was read from, for error messages and the data card.
    pub source_path: PathBuf,
    pub task_index: u32,
    pub instruction: String,
    pub fps: f32,
    pub frames: usize,
    /// Cameras in a fixed order (by name), each with `frames` images.
    pub cameras: Vec<CameraFrames>,
    /// `frames × action_dim`, row-major.
    pub actions: Vec<f32>,
    pub action_dim: usize,
    /// `frames × state_dim` proprioceptive state, row-major.
    pub state: Vec<f32>,
    pub state_dim: usize,
    /// Synthetic sources only: per frame, which pixels of the main camera really move (1) over the motion
    /// stage's gap; `frames × height × width`.
    pub true_motion: Option<Vec<u8>>,
}

/// Canonical camera names (defined with the shard schema).
pub use deltavla_core::schema::camera::{MAIN as MAIN_CAMERA, WRIST as WRIST_CAMERA};

impl Episode {
    pub fn camera(&self, name: &str) -> Option<&CameraFrames> {
        self.cameras.iter().find(|c| c.name == name)
    }
}
