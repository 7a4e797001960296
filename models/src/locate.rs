//! Finding a Depth-Anything V2 model the way users hand one over: a checkpoint file (size read from its
//! shapes), or a weights directory holding the official file names (`depth_anything_v2_vits.pth`, `_vitb`,
//! `_vitl`, or `.safetensors` with the same stem; the smallest present wins), or a reduced model described by
//! `depth_anything_v2.json` in that directory (how the tests use the fixtures' random weights).

use std::path::{Path, PathBuf};

use burn::prelude::*;

use crate::dinov2::DinoV2Config;
use crate::dpt_head::DptHeadConfig;
use crate::weights::{Checkpoint, WeightError};
use crate::{DepthAnythingConfig, DepthAnythingV2};

/// Official checkpoint sizes, smallest first.
const OFFICIAL_SIZES: [&str; 3] = ["vits", "vitb", "vitl"];
/// The description of a reduced model in a weights directory.
pub const CUSTOM_CONFIG_FILE: &str = "depth_anything_v2.json";
/// The licence recorded for weights that are random test values.
pub const RANDOM_TEST_WEIGHTS: &str = "random test weights, not a label";

/// A reduced model's description (`depth_anything_v2.json`).
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CustomConfig {
    weights: String,
    embed_dim: usize,
    depth: usize,
    num_heads: usize,
    native_grid: usize,
    features: usize,
    out_channels: [usize; 4],
    intermediate_layer_idx: [usize; 4],
    input_size: usize,
    #[serde(default)]
    random_test_weights: bool,
}

/// A loaded model and where it came from.
#[derive(Debug)]
pub struct LocatedDepthModel {
    pub model: DepthAnythingV2,
    pub config: DepthAnythingConfig,
    pub file_name: String,
    pub sha256: String,
    /// Short side the model expects its input resized to (518 for the official models).
    pub input_size: usize,
    pub licence: String,
    pub random_test_weights: bool,
}

/// Loads the model at `path` (file or directory); `Ok(None)` for a directory without Depth-Anything weights.
pub fn load_depth_anything(path: &Path, device: &Device) -> Result<Option<LocatedDepthModel>, WeightError> {
    if !path.is_dir() {
        return load_official(path, device).map(Some);
    }
    let custom = path.join(CUSTOM_CONFIG_FILE);
    if custom.is_file() {
        return load_custom(&custom, path, device).map(Some);
    }
    match find_official(path) {
        Some(file) => load_official(&file, device).map(Some),
        None => Ok(None),
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn find_official(dir: &Path) -> Option<PathBuf> {
    OFFICIAL_SIZES.iter().find_map(|size| {
        ["pth", "safetensors"]
            .iter()
            .map(|ext| dir.join(format!("depth_anything_v2_{size}.{ext}")))
            .find(|p| p.is_file())
    })
}

fn load_official(path: &Path, device: &Device) -> Result<LocatedDepthModel, WeightError> {
    let checkpoint = Checkpoint::open(path)?;
    let config = DepthAnythingConfig::detect(&checkpoint)?;
    let model = DepthAnythingV2::from_checkpoint(&checkpoint, &config, device)?;
    Ok(LocatedDepthModel {
        model,
        licence: config.weights_licence().to_string(),
        config,
        file_name: file_name(path),
        sha256: checkpoint.sha256,
        input_size: 518,
        random_test_weights: false,
    })
}

fn load_custom(config_path: &Path, dir: &Path, device: &Device) -> Result<LocatedDepthModel, WeightError> {
    let unsupported = |reason: String| WeightError::Unsupported {
        path: config_path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(config_path).map_err(|e| unsupported(e.to_string()))?;
    let custom: CustomConfig =
        serde_json::from_str(&text).map_err(|e| unsupported(format!("not a valid model description: {e}")))?;
    let config = DepthAnythingConfig {
        encoder_name: "custom".into(),
        encoder: DinoV2Config {
            dim: custom.embed_dim,
            depth: custom.depth,
            heads: custom.num_heads,
            native_grid: custom.native_grid,
            ..DinoV2Config::vits()
        },
        head: DptHeadConfig {
            in_channels: custom.embed_dim,
            features: custom.features,
            out_channels: custom.out_channels,
        },
        taps: custom.intermediate_layer_idx,
    };
    let checkpoint = Checkpoint::open(&dir.join(&custom.weights))?;
    let model = DepthAnythingV2::from_checkpoint(&checkpoint, &config, device)?;
    Ok(LocatedDepthModel {
        model,
        config,
        file_name: custom.weights,
        sha256: checkpoint.sha256,
        input_size: custom.input_size,
        licence: if custom.random_test_weights {
            RANDOM_TEST_WEIGHTS.into()
        } else {
            "unknown (reduced model given by depth_anything_v2.json)".into()
        },
        random_test_weights: custom.random_test_weights,
    })
}
