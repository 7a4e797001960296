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
pub use deltavla_core::RANDOM_TEST_WEIGHTS;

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
pub fn load_depth_anything(
    path: &Path,
    device: &Device,
) -> Result<Option<LocatedDepthModel>, WeightError> {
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

/// Reads a reduced model's JSON description; unreadable or invalid files name themselves in the error.
fn read_description<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, WeightError> {
    let unsupported = |reason: String| WeightError::Unsupported {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(path).map_err(|e| unsupported(e.to_string()))?;
    serde_json::from_str(&text)
        .map_err(|e| unsupported(format!("not a valid model description: {e}")))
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

fn load_custom(
    config_path: &Path,
    dir: &Path,
    device: &Device,
) -> Result<LocatedDepthModel, WeightError> {
    let custom: CustomConfig = read_description(config_path)?;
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

/// SAM's image encoder, either the ViT or MobileSAM's TinyViT.
// One encoder exists per run; the size difference between the variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum SamEncoder {
    Vit(crate::sam_vit::SamVit),
    Tiny(crate::tiny_vit::TinyVit),
}

impl SamEncoder {
    /// `[B, 3, S, S]` preprocessed as `Sam.preprocess` → `[B, C, S/16, S/16]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            SamEncoder::Vit(m) => m.forward(x),
            SamEncoder::Tiny(m) => m.forward(x),
        }
    }

    pub fn out_chans(&self) -> usize {
        match self {
            SamEncoder::Vit(m) => m.out_chans(),
            SamEncoder::Tiny(m) => m.out_chans(),
        }
    }
}

/// A loaded SAM image encoder and where it came from.
#[derive(Debug)]
pub struct LocatedSamEncoder {
    pub encoder: SamEncoder,
    /// `vit_b`, `vit_l`, `vit_h`, `tinyvit` (MobileSAM) or `custom`.
    pub name: String,
    pub file_name: String,
    pub sha256: String,
    /// Input side (1024 for the official models).
    pub img_size: usize,
    pub licence: String,
    pub random_test_weights: bool,
}

/// The description of a reduced SAM encoder in a weights directory.
pub const SAM_CONFIG_FILE: &str = "sam_encoder.json";

/// Official SAM / MobileSAM checkpoint names, in order of preference.
const SAM_FILES: [&str; 4] = [
    "sam_vit_b_01ec64",
    "sam_vit_l_0b3195",
    "sam_vit_h_4b8939",
    "mobile_sam",
];

#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "lowercase")]
enum SamDescription {
    Vit {
        weights: String,
        img_size: usize,
        embed_dim: usize,
        depth: usize,
        num_heads: usize,
        window_size: usize,
        global_attn_indexes: Vec<usize>,
        out_chans: usize,
        #[serde(default)]
        random_test_weights: bool,
    },
    Tinyvit {
        weights: String,
        img_size: usize,
        embed_dims: [usize; 4],
        depths: [usize; 4],
        num_heads: [usize; 4],
        window_sizes: [usize; 4],
        neck: usize,
        #[serde(default)]
        random_test_weights: bool,
    },
}

/// Loads the SAM image encoder at `path` (checkpoint file or weights directory); `Ok(None)` for a directory
/// without SAM weights.
pub fn load_sam_encoder(
    path: &Path,
    device: &Device,
) -> Result<Option<LocatedSamEncoder>, WeightError> {
    if !path.is_dir() {
        return load_official_sam(path, device).map(Some);
    }
    let custom = path.join(SAM_CONFIG_FILE);
    if custom.is_file() {
        return load_custom_sam(&custom, path, device).map(Some);
    }
    let found = SAM_FILES.iter().find_map(|stem| {
        let ext = if *stem == "mobile_sam" { "pt" } else { "pth" };
        [ext, "safetensors"]
            .iter()
            .map(|e| path.join(format!("{stem}.{e}")))
            .find(|p| p.is_file())
    });
    match found {
        Some(file) => load_official_sam(&file, device).map(Some),
        None => Ok(None),
    }
}

fn load_official_sam(path: &Path, device: &Device) -> Result<LocatedSamEncoder, WeightError> {
    use crate::sam_vit::{SamVit, SamVitConfig};
    use crate::tiny_vit::{TinyVit, TinyVitConfig};
    let checkpoint = Checkpoint::open(path)?;
    let (encoder, name) = if checkpoint
        .shape("image_encoder.patch_embed.seq.0.c.weight")
        .is_some()
    {
        let model = TinyVit::from_checkpoint(&checkpoint, &TinyVitConfig::mobile_sam(), device)?;
        (SamEncoder::Tiny(model), "tinyvit")
    } else {
        let (cfg, name) = match checkpoint.shape("image_encoder.pos_embed").and_then(|s| s.get(3).copied()) {
            Some(768) => (SamVitConfig::vit_b(), "vit_b"),
            Some(1024) => (SamVitConfig::vit_l(), "vit_l"),
            Some(1280) => (SamVitConfig::vit_h(), "vit_h"),
            other => {
                return Err(WeightError::Unsupported {
                    path: path.to_path_buf(),
                    reason: format!(
                        "not a SAM ViT-B/L/H or MobileSAM checkpoint (image_encoder.pos_embed width {other:?})"
                    ),
                })
            }
        };
        (
            SamEncoder::Vit(SamVit::from_checkpoint(&checkpoint, &cfg, device)?),
            name,
        )
    };
    Ok(LocatedSamEncoder {
        encoder,
        name: name.into(),
        file_name: file_name(path),
        sha256: checkpoint.sha256,
        img_size: 1024,
        licence: "Apache-2.0".into(),
        random_test_weights: false,
    })
}

fn load_custom_sam(
    config_path: &Path,
    dir: &Path,
    device: &Device,
) -> Result<LocatedSamEncoder, WeightError> {
    use crate::sam_vit::{SamVit, SamVitConfig};
    use crate::tiny_vit::{TinyVit, TinyVitConfig};
    let description: SamDescription = read_description(config_path)?;
    let (encoder, weights, img_size, random) = match description {
        SamDescription::Vit {
            weights,
            img_size,
            embed_dim,
            depth,
            num_heads,
            window_size,
            global_attn_indexes,
            out_chans,
            random_test_weights,
        } => {
            let cfg = SamVitConfig {
                img_size,
                dim: embed_dim,
                depth,
                heads: num_heads,
                window: window_size,
                global_blocks: global_attn_indexes,
                out_chans,
                ..SamVitConfig::vit_b()
            };
            let checkpoint = Checkpoint::open(&dir.join(&weights))?;
            let model = SamVit::from_checkpoint(&checkpoint, &cfg, device)?;
            (
                (SamEncoder::Vit(model), checkpoint.sha256),
                weights,
                img_size,
                random_test_weights,
            )
        }
        SamDescription::Tinyvit {
            weights,
            img_size,
            embed_dims,
            depths,
            num_heads,
            window_sizes,
            neck,
            random_test_weights,
        } => {
            let cfg = TinyVitConfig {
                img_size,
                embed_dims,
                depths,
                num_heads,
                window_sizes,
                neck,
                ..TinyVitConfig::mobile_sam()
            };
            let checkpoint = Checkpoint::open(&dir.join(&weights))?;
            let model = TinyVit::from_checkpoint(&checkpoint, &cfg, device)?;
            (
                (SamEncoder::Tiny(model), checkpoint.sha256),
                weights,
                img_size,
                random_test_weights,
            )
        }
    };
    Ok(LocatedSamEncoder {
        encoder: encoder.0,
        name: "custom".into(),
        file_name: weights,
        sha256: encoder.1,
        img_size,
        licence: if random {
            RANDOM_TEST_WEIGHTS.into()
        } else {
            "unknown (reduced model given by sam_encoder.json)".into()
        },
        random_test_weights: random,
    })
}
