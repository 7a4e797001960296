//! The depth stage: Depth-Anything V2 relative inverse depth of the main camera's frames.
//!
//! Frames go through the Depth-Anything preprocessing kernel (short side to `input_size`, sides multiples
//! of 14, OpenCV cubic, ImageNet mean/std), then the Burn port of the model in batches, then back to the
//! frame's own resolution with bilinear align_corners=True — what the reference `infer_image` returns —
//! stored as f16 `[H, W]` per frame.
//!
//! Weights are found in `--weights DIR` under their official names (`depth_anything_v2_vits.pth`, `_vitb`,
//! `_vitl`, or `.safetensors` with the same stem; the smallest present wins). A reduced model (for tests) is
//! described by `depth_anything_v2.json` in the same directory; if that file says `random_test_weights`,
//! the column is marked "random test weights, not a label" everywhere it is recorded.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use burn::prelude::*;
use deltavla_kernels::preprocess::DepthAnythingPreprocess;
use deltavla_kernels::FrameBatch;
use deltavla_models::dinov2::DinoV2Config;
use deltavla_models::dpt_head::DptHeadConfig;
use deltavla_models::resample::bilinear_align_corners;
use deltavla_models::{Checkpoint, DepthAnythingConfig, DepthAnythingV2};
use serde_json::json;

use crate::dag::{ColumnSpec, Element, Stage, StageContext, StageOutput};
use crate::episode::{Episode, MAIN_CAMERA};
use crate::error::{PipelineError, Result};

pub const DEPTH: &str = "depth";

/// Official checkpoint sizes, smallest first (the first one present is used).
const OFFICIAL_SIZES: [&str; 3] = ["vits", "vitb", "vitl"];
/// The optional description of a reduced model in the weights directory.
pub const CUSTOM_CONFIG_FILE: &str = "depth_anything_v2.json";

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

pub struct DepthStage {
    model: Mutex<DepthAnythingV2>,
    config: DepthAnythingConfig,
    device: Device,
    device_name: String,
    weights_file: String,
    weights_sha256: String,
    licence: String,
    input_size: usize,
    batch: usize,
    random_test_weights: bool,
}

impl DepthStage {
    /// Finds and loads the model in `dir`; `Ok(None)` when the directory holds no Depth-Anything weights.
    pub fn from_weights_dir(dir: &Path, device: Device, device_name: &str) -> Result<Option<DepthStage>> {
        let custom_path = dir.join(CUSTOM_CONFIG_FILE);
        if custom_path.is_file() {
            return Self::from_custom(&custom_path, dir, device, device_name).map(Some);
        }
        match find_official(dir) {
            Some(path) => Self::from_file(&path, device, device_name).map(Some),
            None => Ok(None),
        }
    }

    /// Loads one official checkpoint file (size detected from its shapes).
    pub fn from_file(path: &Path, device: Device, device_name: &str) -> Result<DepthStage> {
        let fail = |e: deltavla_models::WeightError| PipelineError::input(path, None, e.to_string());
        let checkpoint = Checkpoint::open(path).map_err(fail)?;
        let config = DepthAnythingConfig::detect(&checkpoint).map_err(fail)?;
        let model = DepthAnythingV2::from_checkpoint(&checkpoint, &config, &device).map_err(fail)?;
        Ok(DepthStage {
            model: Mutex::new(model),
            licence: config.weights_licence().to_string(),
            config,
            device,
            device_name: device_name.to_string(),
            weights_file: file_name(path),
            weights_sha256: checkpoint.sha256,
            input_size: 518,
            batch: 4,
            random_test_weights: false,
        })
    }

    fn from_custom(config_path: &Path, dir: &Path, device: Device, device_name: &str) -> Result<DepthStage> {
        let text = std::fs::read_to_string(config_path).map_err(|e| PipelineError::io(config_path, e))?;
        let custom: CustomConfig = serde_json::from_str(&text)
            .map_err(|e| PipelineError::input(config_path, None, format!("not a valid model description: {e}")))?;
        let path = dir.join(&custom.weights);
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
        let fail = |e: deltavla_models::WeightError| PipelineError::input(&path, None, e.to_string());
        let checkpoint = Checkpoint::open(&path).map_err(fail)?;
        let model = DepthAnythingV2::from_checkpoint(&checkpoint, &config, &device).map_err(fail)?;
        Ok(DepthStage {
            model: Mutex::new(model),
            licence: if custom.random_test_weights {
                "random test weights, not a label".into()
            } else {
                "unknown (reduced model given by depth_anything_v2.json)".into()
            },
            config,
            device,
            device_name: device_name.to_string(),
            weights_file: custom.weights.clone(),
            weights_sha256: checkpoint.sha256,
            input_size: custom.input_size,
            batch: 4,
            random_test_weights: custom.random_test_weights,
        })
    }

    pub fn producer(&self) -> String {
        let mut producer = format!(
            "Depth-Anything V2 {} (deltavla Burn port), weights {}",
            self.config.encoder_name, self.weights_file
        );
        if self.random_test_weights {
            producer.push_str(" — random test weights, not a label");
        }
        producer
    }

    pub fn licence(&self) -> &str {
        &self.licence
    }

    pub fn random_test_weights(&self) -> bool {
        self.random_test_weights
    }

    /// Depth `[frames, H, W]` of a batch of RGB frames at their own resolution.
    pub fn depth_of(&self, engine: deltavla_kernels::Engine<'_>, batch: &FrameBatch<'_>) -> Result<Vec<f32>> {
        let planes = DepthAnythingPreprocess::with_input_size(self.input_size).run(engine, batch)?;
        self.infer(&planes, batch.height, batch.width)
    }

    /// Depth of `[frames, 3, H', W']` preprocessed planes, resized to `height × width`.
    fn infer(&self, planes: &deltavla_kernels::PlanarBatch, height: usize, width: usize) -> Result<Vec<f32>> {
        let model = self
            .model
            .lock()
            .map_err(|_| PipelineError::Other("depth model lock poisoned".into()))?;
        let per_frame = planes.channels * planes.height * planes.width;
        let mut out = Vec::with_capacity(planes.frames * height * width);
        for start in (0..planes.frames).step_by(self.batch.max(1)) {
            let n = self.batch.min(planes.frames - start);
            let chunk = planes.data[start * per_frame..(start + n) * per_frame].to_vec();
            let x = Tensor::<4>::from_data(
                TensorData::new(chunk, [n, planes.channels, planes.height, planes.width]),
                &self.device,
            );
            let depth = model.forward(x);
            let [_, h, w] = depth.dims();
            let resized = bilinear_align_corners(depth.reshape([n, 1, h, w]), height, width);
            let values = resized
                .into_data()
                .try_into_vec::<f32>()
                .map_err(|e| PipelineError::Other(format!("depth readback: {e:?}")))?;
            out.extend(values);
        }
        Ok(out)
    }
}

impl DepthStage {
    fn columns_at(&self, height: usize, width: usize) -> Vec<ColumnSpec> {
        vec![ColumnSpec {
            name: DEPTH,
            element: Element::F16,
            shape: vec![height, width],
            meaning: if self.random_test_weights {
                "RANDOM TEST WEIGHTS, NOT A LABEL: output of a Depth-Anything V2 network with random weights"
            } else {
                "Depth-Anything V2 relative inverse depth of the main camera at the frame's resolution (larger = nearer)"
            },
        }]
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The first official checkpoint present in `dir`, `.pth` before `.safetensors`.
fn find_official(dir: &Path) -> Option<PathBuf> {
    OFFICIAL_SIZES.iter().find_map(|size| {
        ["pth", "safetensors"]
            .iter()
            .map(|ext| dir.join(format!("depth_anything_v2_{size}.{ext}")))
            .find(|p| p.is_file())
    })
}

impl Stage for DepthStage {
    fn name(&self) -> &'static str {
        "depth"
    }

    fn version(&self) -> u32 {
        1
    }

    fn params(&self) -> serde_json::Value {
        json!({
            "model": format!("Depth-Anything V2 {}", self.config.encoder_name),
            "camera": MAIN_CAMERA,
            "input_size": self.input_size,
            "resize": "short side to input_size, sides multiples of 14, OpenCV cubic (preprocessing kernel)",
            "normalisation": "ImageNet mean/std",
            "output": "relative inverse depth (ReLU of the DPT head), bilinear align_corners=True back to the frame size",
            "storage": "f16",
            "model_device": self.device_name,
            "random_test_weights": self.random_test_weights,
        })
    }

    fn weights_sha256(&self) -> Option<String> {
        Some(self.weights_sha256.clone())
    }

    fn inputs(&self) -> Vec<&'static str> {
        vec!["observation.images.agentview"]
    }

    /// `[0, 0]` here: the stored resolution is the main camera's frame size (see `columns_for`).
    fn columns(&self) -> Vec<ColumnSpec> {
        self.columns_at(0, 0)
    }

    fn columns_for(&self, episode: &Episode) -> Vec<ColumnSpec> {
        match episode.camera(MAIN_CAMERA) {
            Some(camera) => self.columns_at(camera.height, camera.width),
            None => self.columns(),
        }
    }

    fn run(&self, context: &StageContext<'_>, episode: &Episode) -> Result<StageOutput> {
        let camera = episode.camera(MAIN_CAMERA).ok_or_else(|| {
            PipelineError::input(&episode.source_path, Some(&episode.key), "no main camera")
        })?;
        let batch = FrameBatch::new(
            "depth",
            episode.frames,
            camera.height,
            camera.width,
            &camera.pixels,
        )?;
        let depth = self.depth_of(context.engine, &batch)?;
        let mut output = StageOutput::default();
        output.push_f16(DEPTH, vec![episode.frames, camera.height, camera.width], &depth);
        Ok(output)
    }
}
