//! The semantics stage: SAM image-encoder features of the main camera's frames.
//!
//! Frames go through the SAM preprocessing kernel (ResizeLongestSide with Pillow's bilinear, SAM mean/std,
//! zero pad to the encoder's square input), the Burn port of the encoder (SAM ViT-B/L/H or MobileSAM's
//! TinyViT), then `pool`×`pool` average pooling: [256, 64, 64] → [256, 16, 16] for the official models,
//! stored as f16 per frame.
//!
//! Weights are found in `--weights DIR` under their official names (`sam_vit_b_01ec64.pth`,
//! `sam_vit_l_0b3195.pth`, `sam_vit_h_4b8939.pth`, `mobile_sam.pt`, or `.safetensors` with the same stem; the
//! first present in that order is used). A reduced encoder (for tests) is described by `sam_encoder.json`.

use std::path::Path;
use std::sync::Mutex;

use burn::prelude::*;
use deltavla_kernels::preprocess::SamPreprocess;
use deltavla_kernels::FrameBatch;
use deltavla_models::{load_sam_encoder, LocatedSamEncoder, SamEncoder};
use serde_json::json;

use deltavla_core::schema::column::SEMANTICS;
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
pub use deltavla_models::SAM_CONFIG_FILE;

/// Storage precision of the pooled features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Precision {
    F16,
    F32,
}

/// How the features are reduced and stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SemanticsParams {
    /// Average-pooling factor applied to the encoder's output grid (4: DreamVLA's 64 → 16).
    pub pool: usize,
    /// f16 (the default) or f32.
    pub precision: Precision,
    /// Frames per forward pass of the encoder.
    pub batch: usize,
}

impl Default for SemanticsParams {
    fn default() -> Self {
        SemanticsParams {
            pool: 4,
            precision: Precision::F16,
            batch: DEFAULT_SEMANTICS_BATCH,
        }
    }
}

/// Frames per forward pass unless `--semantics-batch` says otherwise (see docs/decisions.md).
pub const DEFAULT_SEMANTICS_BATCH: usize = 2;

pub struct SemanticsStage {
    encoder: Mutex<SamEncoder>,
    device: Device,
    origin: WeightsOrigin,
    /// The Burn device the model runs on, as recorded in the stage parameters.
    device_name: String,
    img_size: usize,
    pool: usize,
    half_precision: bool,
    batch: usize,
    /// Channels and pooled sides of the stored features.
    shape: [usize; 3],
}

/// The registry's entry: runs when `--weights` holds SAM or MobileSAM weights.
pub(crate) fn plan(setup: &StageSetup<'_>) -> Result<Planned> {
    let stage = match setup.weights {
        Some(dir) => SemanticsStage::from_weights_dir(
            dir,
            setup.model_device.clone(),
            setup.model_device_name,
            setup.semantics,
        )?,
        None => None,
    };
    let Some(stage) = stage else {
        return Ok(Planned::Skipped(match setup.weights {
            None => "no --weights given (SAM needs sam_vit_b_01ec64.pth, sam_vit_l_0b3195.pth, sam_vit_h_4b8939.pth or mobile_sam.pt)".to_string(),
            Some(dir) => format!(
                "no SAM weights in {} (looked for sam_vit_b_01ec64/sam_vit_l_0b3195/sam_vit_h_4b8939.pth, mobile_sam.pt, their .safetensors, or {SAM_CONFIG_FILE})",
                dir.display(),
            ),
        }));
    };
    tracing::info!(
        "semantics: {} bytes per frame before compression",
        stage.bytes_per_frame()
    );
    Ok(Planned::Runs(Box::new(stage)))
}

impl SemanticsStage {
    /// Finds and loads the encoder in `dir`; `Ok(None)` when the directory holds no SAM weights.
    pub fn from_weights_dir(
        dir: &Path,
        device: Device,
        device_name: &str,
        params: SemanticsParams,
    ) -> Result<Option<SemanticsStage>> {
        let located = load_sam_encoder(dir, &device)
            .map_err(|e| PipelineError::input(dir, None, e.to_string()))?;
        located
            .map(|l| SemanticsStage::new(l, device, device_name, params))
            .transpose()
    }

    fn new(
        located: LocatedSamEncoder,
        device: Device,
        device_name: &str,
        params: SemanticsParams,
    ) -> Result<SemanticsStage> {
        let pool = params.pool;
        let grid = located.img_size / 16;
        if pool == 0 || !grid.is_multiple_of(pool) {
            return Err(PipelineError::Other(format!(
                "the encoder's {grid}×{grid} output grid is not divisible by the pooling factor {pool}"
            )));
        }
        let channels = located.encoder.out_chans();
        Ok(SemanticsStage {
            origin: WeightsOrigin {
                model: format!("SAM image encoder {}", located.name),
                file: located.file_name,
                sha256: located.sha256,
                licence: located.licence,
                random_test_weights: located.random_test_weights,
            },
            device_name: device_name.to_string(),
            encoder: Mutex::new(located.encoder),
            device,
            img_size: located.img_size,
            pool,
            half_precision: params.precision == Precision::F16,
            batch: params.batch.max(1),
            shape: [channels, grid / pool, grid / pool],
        })
    }

    pub fn random_test_weights(&self) -> bool {
        self.origin.random_test_weights
    }

    /// Bytes one frame's features take in the shard before compression.
    pub fn bytes_per_frame(&self) -> usize {
        self.shape.iter().product::<usize>() * if self.half_precision { 2 } else { 4 }
    }

    /// Whether the encoder's input is computed on the encoder's own device (Burn's wgpu backend) rather
    /// than by the engine and uploaded.
    fn resident(&self) -> bool {
        preprocesses_on_device(&self.device)
    }

    /// Pooled features `[frames, C, G, G]` (flattened) of a batch of RGB frames.
    pub fn features_of(
        &self,
        engine: deltavla_kernels::Engine<'_>,
        batch: &FrameBatch<'_>,
    ) -> Result<Vec<f32>> {
        let preprocess = SamPreprocess::with_target_length(self.img_size);
        let encoder = self
            .encoder
            .lock()
            .map_err(|_| PipelineError::Other("SAM encoder lock poisoned".into()))?;
        let p = self.pool;
        let pooled = |x: Tensor<4>| {
            let features = encoder.forward(x);
            let [n, c, g, _] = features.dims();
            // Non-overlapping p×p means, as a reshape: [n, c, g/p, p, g/p, p] averaged over both p axes.
            features
                .reshape([n, c, g / p, p, g / p, p])
                .mean_dim(5)
                .mean_dim(3)
                .reshape([n, c, g / p, g / p])
        };
        if self.resident() {
            return run_resident_in_batches(
                batch,
                self.batch,
                |part| Ok(preprocess.to_tensor(part, &self.device)?),
                pooled,
            );
        }
        let prepared = preprocess.run(engine, batch)?;
        run_in_batches(&prepared.tensor, self.batch, &self.device, pooled)
    }
}

impl Stage for SemanticsStage {
    fn name(&self) -> &'static str {
        "semantics"
    }

    /// 2: the resize runs Pillow's passes in Pillow's order (vertical first when the height shrinks much
    /// more than the width), so tall downscaled frames can differ by ±1 from version 1's.
    fn version(&self) -> u32 {
        2
    }

    fn params(&self) -> serde_json::Value {
        json!({
            "model": self.origin.model,
            "camera": MAIN_CAMERA,
            "input_size": self.img_size,
            "resize": "ResizeLongestSide (Pillow bilinear, 8-bit), SAM pixel mean/std, zero pad (preprocessing kernel)",
            "pool": self.pool,
            "pooling": "average",
            "storage": if self.half_precision { "f16" } else { "f32" },
            "shape": self.shape,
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

    fn columns_for(&self, _episode: &Episode) -> Vec<ColumnSpec> {
        vec![ColumnSpec {
            name: SEMANTICS,
            element: if self.half_precision {
                Element::F16
            } else {
                Element::F32
            },
            shape: self.shape.to_vec(),
            meaning: if self.origin.random_test_weights {
                "RANDOM TEST WEIGHTS, NOT A LABEL: output of a SAM image encoder with random weights"
            } else {
                "SAM image-encoder features of the main camera, average-pooled (channels × pooled grid)"
            },
        }]
    }

    fn run(
        &self,
        context: &StageContext<'_>,
        episode: &Episode,
        _upstream: &Upstream<'_>,
    ) -> Result<StageOutput> {
        let batch = main_camera_frames(episode, "semantics")?;
        let features = self.features_of(context.engine, &batch)?;
        let mut shape = vec![episode.frames];
        shape.extend(self.shape);
        let mut output = StageOutput::default();
        if self.half_precision {
            output.push_f16(SEMANTICS, shape, &features);
        } else {
            output.push_f32(SEMANTICS, shape, &features);
        }
        Ok(output)
    }
}
