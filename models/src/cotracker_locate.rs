//! Finding CoTracker3 in a weights directory: the official offline checkpoints under their own names
//! (`scaled_offline.pth`, then `baseline_offline.pth`, or `.safetensors` with the same stem; a plain state
//! dict or one wrapped as `{"model": …}`), or a reduced model described by `cotracker3.json`.

use std::path::{Path, PathBuf};

use burn::prelude::*;

use crate::cotracker3::{Cotracker3, Cotracker3Config};
use crate::cotracker_encoder::CotrackerEncoderConfig;
use crate::cotracker_update::UpdateFormerConfig;
use crate::weights::{Checkpoint, WeightError};
use deltavla_core::RANDOM_TEST_WEIGHTS;

/// The description of a reduced CoTracker3 in a weights directory.
pub const COTRACKER_CONFIG_FILE: &str = "cotracker3.json";
/// Official offline checkpoints, preferred first.
const OFFICIAL_OFFLINE: [&str; 2] = ["scaled_offline", "baseline_offline"];
/// CoTracker3's code and weights are released under CC-BY-NC 4.0.
pub const COTRACKER_LICENCE: &str = "CC-BY-NC-4.0";

/// A reduced model's description (`cotracker3.json`); the encoder's widths and the time window are read
/// from the weights.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CustomConfig {
    weights: String,
    stride: usize,
    corr_radius: usize,
    corr_levels: usize,
    model_resolution: [usize; 2],
    hidden_size: usize,
    num_heads: usize,
    time_depth: usize,
    space_depth: usize,
    mlp_ratio: f64,
    #[serde(default)]
    random_test_weights: bool,
}

/// A loaded tracker and where it came from.
#[derive(Debug)]
pub struct LocatedTracker {
    pub model: Cotracker3,
    pub config: Cotracker3Config,
    pub file_name: String,
    pub sha256: String,
    pub licence: String,
    pub random_test_weights: bool,
}

/// Loads CoTracker3 from `dir`; `Ok(None)` when the directory holds neither official weights nor a
/// description.
pub fn load_cotracker3(dir: &Path, device: &Device) -> Result<Option<LocatedTracker>, WeightError> {
    let custom = dir.join(COTRACKER_CONFIG_FILE);
    if custom.is_file() {
        return load_custom(&custom, dir, device).map(Some);
    }
    let Some(path) = find_official(dir) else {
        return Ok(None);
    };
    let checkpoint = open_unwrapped(&path)?;
    let mut config = Cotracker3Config::official_offline();
    config.encoder = CotrackerEncoderConfig::detect(&checkpoint, "fnet", config.encoder.stride)?;
    config.window_len = window_of(&checkpoint)?;
    let model = Cotracker3::from_checkpoint(&checkpoint, &config, device)?;
    Ok(Some(LocatedTracker {
        model,
        config,
        file_name: file_name(&path),
        sha256: checkpoint.sha256,
        licence: COTRACKER_LICENCE.into(),
        random_test_weights: false,
    }))
}

fn find_official(dir: &Path) -> Option<PathBuf> {
    OFFICIAL_OFFLINE.iter().find_map(|stem| {
        ["pth", "safetensors"]
            .iter()
            .map(|ext| dir.join(format!("{stem}.{ext}")))
            .find(|p| p.is_file())
    })
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The checkpoint's tensors, with a `model.` wrapper removed when every key has it.
fn open_unwrapped(path: &Path) -> Result<Checkpoint, WeightError> {
    let checkpoint = Checkpoint::open(path)?;
    let wrapped = !checkpoint.tensors.is_empty()
        && checkpoint.tensors.keys().all(|k| k.starts_with("model."));
    Ok(if wrapped {
        checkpoint.strip_prefix("model.")
    } else {
        checkpoint
    })
}

/// The time window, from the `time_emb` buffer `[1, window, input_dim]`.
fn window_of(checkpoint: &Checkpoint) -> Result<usize, WeightError> {
    checkpoint
        .shape("time_emb")
        .and_then(|s| (s.len() == 3).then_some(s[1]))
        .ok_or_else(|| WeightError::Unsupported {
            path: checkpoint.path.clone(),
            reason: "not a CoTracker3 checkpoint: no [1, window, D] time_emb".into(),
        })
}

fn dim(checkpoint: &Checkpoint, key: &str, axis: usize) -> Result<usize, WeightError> {
    checkpoint
        .shape(key)
        .and_then(|s| s.get(axis).copied())
        .ok_or_else(|| WeightError::Unsupported {
            path: checkpoint.path.clone(),
            reason: format!("not a CoTracker3 checkpoint: no tensor {key}"),
        })
}

fn load_custom(
    description: &Path,
    dir: &Path,
    device: &Device,
) -> Result<LocatedTracker, WeightError> {
    let text = std::fs::read_to_string(description).map_err(|e| WeightError::Unsupported {
        path: description.to_path_buf(),
        reason: e.to_string(),
    })?;
    let custom: CustomConfig =
        serde_json::from_str(&text).map_err(|e| WeightError::Unsupported {
            path: description.to_path_buf(),
            reason: format!("not a valid model description: {e}"),
        })?;
    let checkpoint = open_unwrapped(&dir.join(&custom.weights))?;
    let config = Cotracker3Config {
        encoder: CotrackerEncoderConfig::detect(&checkpoint, "fnet", custom.stride)?,
        update: UpdateFormerConfig {
            input_dim: dim(&checkpoint, "updateformer.input_transform.weight", 1)?,
            hidden: custom.hidden_size,
            heads: custom.num_heads,
            time_depth: custom.time_depth,
            space_depth: custom.space_depth,
            mlp_ratio: custom.mlp_ratio,
            virtual_tracks: dim(&checkpoint, "updateformer.virual_tracks", 1)?,
        },
        window_len: window_of(&checkpoint)?,
        corr_radius: custom.corr_radius,
        corr_levels: custom.corr_levels,
        corr_hidden: dim(&checkpoint, "corr_mlp.fc1.weight", 0)?,
        corr_out: dim(&checkpoint, "corr_mlp.fc2.weight", 0)?,
        model_resolution: custom.model_resolution,
    };
    let model = Cotracker3::from_checkpoint(&checkpoint, &config, device)?;
    Ok(LocatedTracker {
        model,
        config,
        file_name: custom.weights,
        sha256: checkpoint.sha256,
        licence: if custom.random_test_weights {
            RANDOM_TEST_WEIGHTS.into()
        } else {
            "unknown (reduced model given by cotracker3.json)".into()
        },
        random_test_weights: custom.random_test_weights,
    })
}
