//! CoTracker3 as the motion stage's point tracker, with DreamVLA's recipe (which the paper's labels come
//! from): each (t, t′) pair is a two-frame clip of the tracking-resolution frames, the grid points are queried
//! at the clip's first frame, and the offline predictor runs on it (model resolution, 6 × 6 support grid,
//! 6 iterations, visibility > 0.9). The displacement is the track at t′ minus the query point.
//!
//! Weights come from `--weights DIR` (`scaled_offline.pth`, `baseline_offline.pth`, or a reduced model in
//! `cotracker3.json`); CoTracker3's code and weights are CC-BY-NC 4.0, and the motion columns say so.

use std::sync::Mutex;

use burn::prelude::*;
use deltavla_core::WeightsOrigin;
use deltavla_kernels::preprocess::CotrackerPreprocess;
use deltavla_kernels::{Engine, FrameBatch};
use deltavla_models::{
    load_cotracker3, Cotracker3, PREDICTOR_ITERS, SUPPORT_GRID, VISIBILITY_THRESHOLD,
};
use serde_json::json;

use crate::error::{PipelineError, Result};
use crate::stages::model_label::preprocesses_on_device;
use crate::stages::motion::PointTracker;

/// Clips per refinement pass, and clips whose frames are encoded together (each frame once, though it
/// belongs to two clips). Fixed, so the output does not depend on how work is split; the refinement batch
/// is small because the correlation samples `(2r+1)²` features per point and frame.
const CLIPS_PER_BATCH: usize = 4;
const CLIPS_PER_ENCODING: usize = 32;

pub struct CotrackerTracker {
    model: Mutex<Cotracker3>,
    device: Device,
    origin: WeightsOrigin,
    /// The Burn device the model runs on, as recorded in the tracker's parameters.
    device_name: String,
    /// `(height, width)` the model runs at.
    model_resolution: [usize; 2],
}

impl CotrackerTracker {
    /// Finds and loads CoTracker3 in `dir`; `Ok(None)` when the directory holds no CoTracker3 weights.
    pub fn from_weights_dir(
        dir: &std::path::Path,
        device: Device,
        device_name: &str,
    ) -> Result<Option<CotrackerTracker>> {
        let located = load_cotracker3(dir, &device)
            .map_err(|e| PipelineError::input(dir, None, e.to_string()))?;
        Ok(located.map(|l| CotrackerTracker {
            model_resolution: l.model.model_resolution(),
            origin: WeightsOrigin {
                model: "CoTracker3 offline".into(),
                file: l.file_name,
                sha256: l.sha256,
                licence: l.licence,
                random_test_weights: l.random_test_weights,
            },
            model: Mutex::new(l.model),
            device,
            device_name: device_name.to_string(),
        }))
    }

    pub fn random_test_weights(&self) -> bool {
        self.origin.random_test_weights
    }

    /// Whether the frames are resized on the model's own device (Burn's wgpu backend).
    fn resident(&self) -> bool {
        preprocesses_on_device(&self.device)
    }
}

impl PointTracker for CotrackerTracker {
    fn name(&self) -> String {
        self.origin.producer()
    }

    fn params(&self) -> serde_json::Value {
        json!({
            "clips": "two frames (t, target), queried at the first",
            "model_resolution": self.model_resolution,
            "support_grid": SUPPORT_GRID,
            "iterations": PREDICTOR_ITERS,
            "visibility_threshold": VISIBILITY_THRESHOLD,
            "model_device": self.device_name,
            "preprocessing_on": if self.resident() { "the model's device (Burn op)" } else { "the engine" },
            "random_test_weights": self.origin.random_test_weights,
        })
    }

    fn licence(&self) -> String {
        self.origin.licence.clone()
    }

    fn weights_sha256(&self) -> Option<String> {
        Some(self.origin.sha256.clone())
    }

    fn random_test_weights(&self) -> bool {
        self.origin.random_test_weights
    }

    fn track(
        &self,
        engine: Engine<'_>,
        resize: &CotrackerPreprocess,
        frames: &FrameBatch<'_>,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<(Vec<[f32; 2]>, Vec<bool>)> {
        let model = self
            .model
            .lock()
            .map_err(|_| PipelineError::Other("CoTracker3 model lock poisoned".into()))?;
        // On Burn's wgpu backend each group's frames are resized on the model's device (the resample as a
        // Burn op); on Flex the engine resizes the episode once and the planes are host memory already.
        let planes = if self.resident() {
            None
        } else {
            Some(resize.run(engine, frames)?)
        };
        let (h, w) = (resize.height, resize.width);
        let n = queries.len();
        let query_values: Vec<f32> = queries.iter().flat_map(|q| [0.0, q[0], q[1]]).collect();
        let mut displacement = Vec::with_capacity(pairs.len() * n);
        let mut visible = Vec::with_capacity(pairs.len() * n);
        for group in pairs.chunks(CLIPS_PER_ENCODING) {
            let first = group.iter().map(|p| p.0.min(p.1)).min().unwrap_or(0) as usize;
            let last = group.iter().map(|p| p.0.max(p.1)).max().unwrap_or(0) as usize;
            let span = last + 1 - first;
            let clip_frames = match &planes {
                Some(planes) => {
                    let frame_len = 3 * h * w;
                    let pixels = planes.data[first * frame_len..(last + 1) * frame_len].to_vec();
                    Tensor::<4>::from_data(TensorData::new(pixels, [span, 3, h, w]), &self.device)
                }
                None => resize.to_tensor(&frames.slice(first, last + 1), &self.device)?,
            };
            let encoded = model.encode(model.resize_for_model(clip_frames));
            for chunk in group.chunks(CLIPS_PER_BATCH) {
                let rows: Vec<usize> = chunk
                    .iter()
                    .flat_map(|&(t, target)| [t as usize - first, target as usize - first])
                    .collect();
                let clip_queries = query_values.repeat(chunk.len());
                let prediction = model
                    .predict_encoded(encoded.select(&rows), chunk.len(), 2, [h, w], &clip_queries)
                    .map_err(|e| {
                        PipelineError::Other(format!("CoTracker3 output readback: {e:?}"))
                    })?;
                for clip in 0..chunk.len() {
                    for (i, q) in queries.iter().enumerate() {
                        // Frame 1 of the clip is the target frame.
                        let at = (clip * 2 + 1) * n + i;
                        displacement.push([
                            prediction.tracks[2 * at] - q[0],
                            prediction.tracks[2 * at + 1] - q[1],
                        ]);
                        visible.push(prediction.visible[at]);
                    }
                }
            }
        }
        Ok((displacement, visible))
    }
}
