//! `<log_dir>/run.json`: what `train serve` needs to rebuild a run's models without its shards — the
//! manifest (paths made absolute), the shard layout the modules were sized from, the frame size the
//! dataset stored, and the tokenizer's hash. Written atomically by `train` before the first phase.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::{frame_size, DatasetIndex, LabelsPresent};
use crate::error::{Result, TrainError};
use crate::manifest::Manifest;
use crate::model::pwke::LabelMaps;
use deltavla_core::schema::camera;

/// The record's file name inside the log directory.
pub const RUN_RECORD: &str = "run.json";

/// Bumped when a field changes meaning; a record of another version is refused by name.
const RECORD_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunRecord {
    pub version: u32,
    /// The manifest as trained, every path absolute.
    pub manifest: Manifest,
    pub action_dim: usize,
    pub state_dim: usize,
    pub maps: LabelMaps,
    pub labels: LabelsPresent,
    /// `[height, width]` of the main camera's stored frames (the first training episode's).
    pub frame_size: [usize; 2],
    /// The same for the wrist camera, when the model reads it.
    pub wrist_frame_size: Option<[usize; 2]>,
    /// SHA-256 of the tokenizer kept beside the record (`tokenizer.json`).
    pub tokenizer_sha256: String,
}

fn absolute(path: &Path) -> Result<PathBuf> {
    std::path::absolute(path).map_err(|e| TrainError::io(path, e))
}

impl RunRecord {
    pub(crate) fn new(
        manifest: &Manifest,
        index: &DatasetIndex,
        maps: LabelMaps,
        tokenizer_sha256: &str,
    ) -> Result<RunRecord> {
        let mut manifest = manifest.clone();
        manifest.data.shards = manifest
            .data
            .shards
            .iter()
            .map(|p| absolute(p))
            .collect::<Result<_>>()?;
        manifest.output.checkpoint_dir = absolute(&manifest.output.checkpoint_dir)?;
        manifest.output.log_dir = absolute(&manifest.output.log_dir)?;
        manifest.model.geometry_backbone = manifest
            .model
            .geometry_backbone
            .as_deref()
            .map(absolute)
            .transpose()?;
        manifest.model.tokenizer = manifest
            .model
            .tokenizer
            .as_deref()
            .map(absolute)
            .transpose()?;
        manifest.model.weights = manifest
            .model
            .weights
            .as_deref()
            .map(absolute)
            .transpose()?;
        manifest.eval.script = manifest.eval.script.as_deref().map(absolute).transpose()?;
        let first = index.episodes.first().ok_or_else(|| {
            TrainError::shards(&manifest.data.shards[0], "the shards hold no episode")
        })?;
        let wrist_frame_size = if manifest.model.wrist_camera {
            Some(frame_size(index, first, camera::WRIST)?)
        } else {
            None
        };
        Ok(RunRecord {
            version: RECORD_VERSION,
            action_dim: index.layout.action_dim,
            state_dim: index.layout.state_dim,
            maps,
            labels: index.labels.clone(),
            frame_size: frame_size(index, first, camera::MAIN)?,
            wrist_frame_size,
            tokenizer_sha256: tokenizer_sha256.to_string(),
            manifest,
        })
    }

    pub(crate) fn write(&self) -> Result<()> {
        let path = self.manifest.output.log_dir.join(RUN_RECORD);
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| TrainError::shards(&path, e.to_string()))?;
        deltavla_core::atomic::write_atomic(&path, format!("{text}\n").as_bytes())
            .map_err(|e| TrainError::io(&path, e))
    }

    /// Reads the record of the run at `dir`: the log directory itself (it holds `run.json`), or a
    /// directory with exactly one child that does (`runs/tiny` for `runs/tiny/logs`).
    pub fn locate(dir: &Path) -> Result<(PathBuf, RunRecord)> {
        let direct = dir.join(RUN_RECORD);
        let path = if direct.is_file() {
            direct
        } else {
            let entries = std::fs::read_dir(dir).map_err(|e| TrainError::io(dir, e))?;
            let mut found: Vec<PathBuf> = entries
                .flatten()
                .map(|e| e.path().join(RUN_RECORD))
                .filter(|p| p.is_file())
                .collect();
            found.sort();
            match found.len() {
                1 => found.remove(0),
                0 => {
                    return Err(TrainError::shards(
                        dir,
                        format!("no {RUN_RECORD} here or in a subdirectory: pass the log_dir of a `train` run"),
                    ))
                }
                _ => {
                    return Err(TrainError::shards(
                        dir,
                        format!(
                            "several runs here ({}); pass one of their log directories",
                            found
                                .iter()
                                .filter_map(|p| p.parent())
                                .map(|p| p.display().to_string())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ))
                }
            }
        };
        let text = std::fs::read_to_string(&path).map_err(|e| TrainError::io(&path, e))?;
        let record: RunRecord = serde_json::from_str(&text)
            .map_err(|e| TrainError::shards(&path, format!("corrupt run record: {e}")))?;
        if record.version != RECORD_VERSION {
            return Err(TrainError::shards(
                &path,
                format!(
                    "run record version {} (this train reads version {RECORD_VERSION})",
                    record.version
                ),
            ));
        }
        let log_dir = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| dir.to_path_buf());
        Ok((log_dir, record))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("deltavla-run-record-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_run_is_found_in_its_log_dir_or_its_one_child_and_otherwise_named() {
        let dir = scratch("locate");
        let none = RunRecord::locate(&dir).unwrap_err().to_string();
        assert!(none.contains("no run.json here"), "{none}");
        for run in ["a", "b"] {
            std::fs::create_dir_all(dir.join(run)).unwrap();
            std::fs::write(dir.join(run).join(RUN_RECORD), "{\"version\": 1}").unwrap();
        }
        let several = RunRecord::locate(&dir).unwrap_err().to_string();
        assert!(several.contains("several runs here"), "{several}");
        // One child: found, and an incomplete record is an error naming the file, never a default.
        std::fs::remove_dir_all(dir.join("b")).unwrap();
        let corrupt = RunRecord::locate(&dir).unwrap_err().to_string();
        assert!(
            corrupt.contains("a/run.json") && corrupt.contains("corrupt run record"),
            "{corrupt}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
