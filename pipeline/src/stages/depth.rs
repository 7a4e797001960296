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

use std::path::Path;
use std::sync::Mutex;

use burn::prelude::*;
use deltavla_kernels::preprocess::DepthAnythingPreprocess;
use deltavla_kernels::FrameBatch;
use deltavla_models::bilinear_align_corners;
use deltavla_models::{load_depth_anything, DepthAnythingV2, LocatedDepthModel};
use serde_json::json;

use deltavla_core::schema::column::DEPTH;
use deltavla_core::WeightsOrigin;

use crate::dag::{
    ColumnSpec, Element, Producer, Stage, StageContext, StageInput, StageOutput, Upstream,
};
use crate::episode::{Episode, MAIN_CAMERA};
use crate::error::{PipelineError, Result};
use crate::stages::model_label::{
    main_camera_frames, preprocesses_on_device, producer_of, run_in_batches,
    run_resident_in_batches,
};
use crate::stages::{Planned, StageSetup};

pub use deltavla_models::CUSTOM_CONFIG_FILE;

/// Frames per forward pass unless `--depth-batch` says otherwise (see docs/decisions.md for the measurement).
pub const DEFAULT_DEPTH_BATCH: usize = 4;

pub struct DepthStage {
    model: Mutex<DepthAnythingV2>,
    device: Device,
    origin: WeightsOrigin,
    /// The Burn device the model runs on, as recorded in the stage parameters.
    device_name: String,
    input_size: usize,
    batch: usize,
}

/// The registry's entry: runs when `--weights` holds a Depth-Anything V2 checkpoint.
pub(crate) fn plan(setup: &StageSetup<'_>) -> Result<Planned> {
    let stage = match setup.weights {
        Some(dir) => {
            DepthStage::from_weights_dir(dir, setup.model_device.clone(), setup.model_device_name)?
                .map(|stage| stage.with_batch(setup.depth_batch))
        }
        None => None,
    };
    Ok(match stage {
        Some(stage) => Planned::Runs(Box::new(stage)),
        None => Planned::Skipped(match setup.weights {
            None => "no --weights given (Depth-Anything V2 needs depth_anything_v2_vits.pth, _vitb or _vitl)".to_string(),
            Some(dir) => format!(
                "no Depth-Anything V2 weights in {} (looked for depth_anything_v2_vits/vitb/vitl.pth or .safetensors, or {CUSTOM_CONFIG_FILE})",
                dir.display(),
            ),
        }),
    })
}

impl DepthStage {
    /// Finds and loads the model in `dir`; `Ok(None)` when the directory holds no Depth-Anything weights.
    pub fn from_weights_dir(
        dir: &Path,
        device: Device,
        device_name: &str,
    ) -> Result<Option<DepthStage>> {
        let located = load_depth_anything(dir, &device)
            .map_err(|e| PipelineError::input(dir, None, e.to_string()))?;
        Ok(located.map(|l| DepthStage::new(l, device, device_name)))
    }

    /// Loads one official checkpoint file (size detected from its shapes).
    pub fn from_file(path: &Path, device: Device, device_name: &str) -> Result<DepthStage> {
        let located = load_depth_anything(path, &device)
            .map_err(|e| PipelineError::input(path, None, e.to_string()))?
            .ok_or_else(|| {
                PipelineError::input(path, None, "holds no Depth-Anything V2 weights")
            })?;
        Ok(DepthStage::new(located, device, device_name))
    }

    fn new(located: LocatedDepthModel, device: Device, device_name: &str) -> DepthStage {
        DepthStage {
            origin: WeightsOrigin {
                model: format!("Depth-Anything V2 {}", located.config.encoder_name),
                file: located.file_name,
                sha256: located.sha256,
                licence: located.licence,
                random_test_weights: located.random_test_weights,
            },
            device_name: device_name.to_string(),
            model: Mutex::new(located.model),
            device,
            input_size: located.input_size,
            batch: DEFAULT_DEPTH_BATCH,
        }
    }

    /// Frames per forward pass (at least 1).
    pub fn with_batch(mut self, batch: usize) -> DepthStage {
        self.batch = batch.max(1);
        self
    }

    /// Whether the model input is computed on the model's own device (Burn's wgpu backend) rather than
    /// by the engine and uploaded.
    fn resident(&self) -> bool {
        preprocesses_on_device(&self.device)
    }

    pub fn random_test_weights(&self) -> bool {
        self.origin.random_test_weights
    }

    /// Depth `[frames, H, W]` of a batch of RGB frames at their own resolution.
    pub fn depth_of(
        &self,
        engine: deltavla_kernels::Engine<'_>,
        batch: &FrameBatch<'_>,
    ) -> Result<Vec<f32>> {
        let preprocess = DepthAnythingPreprocess::with_input_size(self.input_size);
        if self.resident() {
            return self.infer_resident(&preprocess, batch);
        }
        let planes = preprocess.run(engine, batch)?;
        self.infer(&planes, batch.height, batch.width)
    }

    /// Frames → preprocessing → model → resize, all on the model's device; one read-back per batch.
    fn infer_resident(
        &self,
        preprocess: &DepthAnythingPreprocess,
        frames: &FrameBatch<'_>,
    ) -> Result<Vec<f32>> {
        let model = self
            .model
            .lock()
            .map_err(|_| PipelineError::Other("depth model lock poisoned".into()))?;
        run_resident_in_batches(
            frames,
            self.batch,
            |part| Ok(preprocess.to_tensor(part, &self.device)?),
            |x| {
                let depth = model.forward(x);
                let [n, h, w] = depth.dims();
                bilinear_align_corners(depth.reshape([n, 1, h, w]), frames.height, frames.width)
            },
        )
    }

    /// Depth of `[frames, 3, H', W']` preprocessed planes, resized to `height × width`.
    fn infer(
        &self,
        planes: &deltavla_kernels::PlanarBatch,
        height: usize,
        width: usize,
    ) -> Result<Vec<f32>> {
        let model = self
            .model
            .lock()
            .map_err(|_| PipelineError::Other("depth model lock poisoned".into()))?;
        run_in_batches(planes, self.batch, &self.device, |x| {
            let depth = model.forward(x);
            let [n, h, w] = depth.dims();
            bilinear_align_corners(depth.reshape([n, 1, h, w]), height, width)
        })
    }
}

impl DepthStage {
    fn columns_at(&self, height: usize, width: usize) -> Vec<ColumnSpec> {
        vec![ColumnSpec {
            name: DEPTH,
            element: Element::F16,
            shape: vec![height, width],
            meaning: if self.origin.random_test_weights {
                "RANDOM TEST WEIGHTS, NOT A LABEL: output of a Depth-Anything V2 network with random weights"
            } else {
                "Depth-Anything V2 relative inverse depth of the main camera at the frame's resolution (larger = nearer)"
            },
        }]
    }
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
            "model": self.origin.model,
            "camera": MAIN_CAMERA,
            "input_size": self.input_size,
            "resize": "short side to input_size, sides multiples of 14, OpenCV cubic (preprocessing kernel)",
            "normalisation": "ImageNet mean/std",
            "output": "relative inverse depth (ReLU of the DPT head), bilinear align_corners=True back to the frame size",
            "storage": "f16",
            "model_device": self.device_name,
            "batch": self.batch,
            "preprocessing_on": if self.resident() { "the model's device (Burn op)" } else { "the engine" },
            "random_test_weights": self.origin.random_test_weights,
        })
    }

    fn inputs(&self) -> Vec<StageInput> {
        vec![StageInput::Camera(MAIN_CAMERA)]
    }

    fn producer(&self) -> Producer {
        producer_of(&self.origin)
    }

    /// Stored at the main camera's frame size.
    fn columns_for(&self, episode: &Episode) -> Vec<ColumnSpec> {
        match episode.camera(MAIN_CAMERA) {
            Some(camera) => self.columns_at(camera.height, camera.width),
            None => self.columns_at(0, 0),
        }
    }

    fn run(
        &self,
        context: &StageContext<'_>,
        episode: &Episode,
        _upstream: &Upstream<'_>,
    ) -> Result<StageOutput> {
        let batch = main_camera_frames(episode, "depth")?;
        let depth = self.depth_of(context.engine, &batch)?;
        let mut output = StageOutput::default();
        output.push_f16(
            DEPTH,
            vec![episode.frames, batch.height, batch.width],
            &depth,
        );
        Ok(output)
    }
}
