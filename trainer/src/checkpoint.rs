//! Checkpoints: `<checkpoint_dir>/<stage>/step-NNNNNNNN/{model.bpk, optimizer.bpk, state.json}` written
//! completely, then `<stage>/latest.json` atomically points at it (temp file + rename), then older step
//! directories are removed. A killed run leaves at worst an unreferenced, incomplete step directory.
//! `model.bpk` holds the trainable parameters only (`trainable_record.rs`).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::LoaderPosition;
use crate::error::{Result, TrainError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub stage: String,
    /// Optimiser steps taken.
    pub step: usize,
    pub position: LoaderPosition,
    /// The stage ran all its steps.
    pub finished: bool,
    /// Episodes per shuffle window when the checkpoint was written: the position means nothing under
    /// another window (older checkpoints have none).
    #[serde(default)]
    pub shuffle_episodes: Option<usize>,
    /// SHA-256 of the tokenizer.json the model's instruction embedding was trained with (older
    /// checkpoints have none).
    #[serde(default)]
    pub tokenizer_sha256: Option<String>,
    /// Fingerprint of the frozen pretrained weights the model was built on (`model.weights`,
    /// `model.geometry_backbone`): the checkpoint holds only the trainable tensors, so it is only
    /// meaningful over the same base. None: no pretrained weights (or an older checkpoint).
    #[serde(default)]
    pub base_weights: Option<String>,
}

#[derive(Debug, Serialize, Deserialize)]
struct Latest {
    directory: String,
}

pub fn stage_dir(root: &Path, stage: &str) -> PathBuf {
    root.join(stage)
}

/// The directory of the checkpoint written at `step`.
pub fn step_dir(root: &Path, stage: &str, step: usize) -> PathBuf {
    stage_dir(root, stage).join(format!("step-{step:08}"))
}

/// The copy of the checkpoint with the best closed-loop success rate.
pub fn best_dir(root: &Path, stage: &str) -> PathBuf {
    stage_dir(root, stage).join("best")
}

/// The checkpoints a stage has on disk, for error messages: `step-00000060 (latest), best (step 40)`.
pub fn available(root: &Path, stage: &str) -> String {
    let mut names: Vec<String> = std::fs::read_dir(stage_dir(root, stage))
        .map(|entries| {
            entries
                .flatten()
                .filter(|e| e.path().join("state.json").is_file())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    if names.is_empty() {
        "no checkpoints".into()
    } else {
        names.join(", ")
    }
}

/// Copies the checkpoint at `dir` to the stage's `best` directory (replacing the previous best: the new
/// copy is complete before the old one is removed).
pub fn keep_best(root: &Path, stage: &str, dir: &Path, record: &serde_json::Value) -> Result<()> {
    let best = best_dir(root, stage);
    let staging = stage_dir(root, stage).join(".best.partial");
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(|e| TrainError::io(&staging, e))?;
    }
    std::fs::create_dir_all(&staging).map_err(|e| TrainError::io(&staging, e))?;
    for name in ["model.bpk", "state.json"] {
        std::fs::copy(dir.join(name), staging.join(name))
            .map_err(|e| TrainError::io(dir.join(name), e))?;
    }
    let text = serde_json::to_string_pretty(record)
        .map_err(|e| TrainError::shards(&staging, e.to_string()))?;
    write_atomic(&staging.join("best.json"), format!("{text}\n").as_bytes())?;
    let previous = stage_dir(root, stage).join(".best.previous");
    if best.exists() {
        if previous.exists() {
            std::fs::remove_dir_all(&previous).map_err(|e| TrainError::io(&previous, e))?;
        }
        std::fs::rename(&best, &previous).map_err(|e| TrainError::io(&best, e))?;
    }
    std::fs::rename(&staging, &best).map_err(|e| TrainError::io(&best, e))?;
    if previous.exists() {
        std::fs::remove_dir_all(&previous).map_err(|e| TrainError::io(&previous, e))?;
    }
    Ok(())
}

/// The newest complete checkpoint of a stage: its directory and state.
pub fn latest(root: &Path, stage: &str) -> Result<Option<(PathBuf, CheckpointState)>> {
    let pointer = stage_dir(root, stage).join("latest.json");
    let Ok(text) = std::fs::read_to_string(&pointer) else {
        return Ok(None);
    };
    let latest: Latest = serde_json::from_str(&text)
        .map_err(|e| TrainError::shards(&pointer, format!("corrupt checkpoint pointer: {e}")))?;
    let dir = stage_dir(root, stage).join(latest.directory);
    let state_path = dir.join("state.json");
    let text = std::fs::read_to_string(&state_path).map_err(|e| TrainError::io(&state_path, e))?;
    let state = serde_json::from_str(&text)
        .map_err(|e| TrainError::shards(&state_path, format!("corrupt checkpoint state: {e}")))?;
    Ok(Some((dir, state)))
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    deltavla_core::atomic::write_atomic(path, bytes).map_err(|e| TrainError::io(path, e))
}

/// Creates the directory for a new checkpoint; the caller writes the model and optimiser into it, then
/// calls `commit`.
pub fn begin(root: &Path, stage: &str, step: usize) -> Result<PathBuf> {
    let dir = step_dir(root, stage, step);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| TrainError::io(&dir, e))?;
    }
    std::fs::create_dir_all(&dir).map_err(|e| TrainError::io(&dir, e))?;
    Ok(dir)
}

pub fn commit(root: &Path, dir: &Path, state: &CheckpointState) -> Result<()> {
    let text =
        serde_json::to_string_pretty(state).map_err(|e| TrainError::shards(dir, e.to_string()))?;
    write_atomic(&dir.join("state.json"), text.as_bytes())?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let pointer = stage_dir(root, &state.stage).join("latest.json");
    let latest = serde_json::to_string(&Latest {
        directory: name.clone(),
    })
    .map_err(|e| TrainError::shards(dir, e.to_string()))?;
    write_atomic(&pointer, latest.as_bytes())?;
    if let Ok(entries) = std::fs::read_dir(stage_dir(root, &state.stage)) {
        for entry in entries.flatten() {
            let other = entry.file_name().to_string_lossy().into_owned();
            if other.starts_with("step-") && other != name {
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
    }
    Ok(())
}
