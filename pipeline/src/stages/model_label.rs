//! What the model-label stages (depth, semantics) share: who produced their columns, the main camera's
//! frames as a kernel batch, and running a Burn model a few frames at a time, either over planes the
//! engine preprocessed or over inputs computed on the model's own device.

use burn::prelude::*;
use deltavla_kernels::{is_host_device, FrameBatch, PlanarBatch};

use deltavla_core::WeightsOrigin;

use crate::dag::Producer;
use crate::episode::{Episode, MAIN_CAMERA};
use crate::error::{PipelineError, Result};

/// The producer of a model stage's columns: the model and its weights file, their licence and SHA-256.
pub fn producer_of(origin: &WeightsOrigin) -> Producer {
    Producer {
        name: origin.producer(),
        licence: origin.licence.clone(),
        weights_sha256: Some(origin.sha256.clone()),
    }
}

/// The episode's main-camera frames as one kernel batch.
pub fn main_camera_frames<'a>(episode: &'a Episode, stage: &str) -> Result<FrameBatch<'a>> {
    let camera = episode.camera(MAIN_CAMERA).ok_or_else(|| {
        PipelineError::input(&episode.source_path, Some(&episode.key), "no main camera")
    })?;
    Ok(FrameBatch::new(
        stage,
        episode.frames,
        camera.height,
        camera.width,
        &camera.pixels,
    )?)
}

/// Runs `model` on `[frames, C, H, W]` planes `batch` frames at a time; returns every output, flattened.
pub fn run_in_batches(
    planes: &PlanarBatch,
    batch: usize,
    device: &Device,
    model: impl Fn(Tensor<4>) -> Tensor<4>,
) -> Result<Vec<f32>> {
    let per_frame = planes.channels * planes.height * planes.width;
    let mut out = Vec::new();
    for start in (0..planes.frames).step_by(batch.max(1)) {
        let n = batch.max(1).min(planes.frames - start);
        let chunk = planes.data[start * per_frame..(start + n) * per_frame].to_vec();
        let x = Tensor::<4>::from_data(
            TensorData::new(chunk, [n, planes.channels, planes.height, planes.width]),
            device,
        );
        out.extend(read_back(model(x))?);
    }
    Ok(out)
}

/// Whether a model on `device` gets its input computed on that device (Burn's wgpu backend: the
/// preprocessing runs there as a Burn op, and only the model's output is read back) rather than by the
/// engine and uploaded (Flex, whose tensors are host memory anyway).
pub fn preprocesses_on_device(device: &Device) -> bool {
    !is_host_device(device)
}

/// Runs `model` on `frames` `batch` frames at a time, each part's input computed by `input` on the model's
/// device; one read-back per part. Returns every output, flattened.
pub fn run_resident_in_batches(
    frames: &FrameBatch<'_>,
    batch: usize,
    input: impl Fn(&FrameBatch<'_>) -> Result<Tensor<4>>,
    model: impl Fn(Tensor<4>) -> Tensor<4>,
) -> Result<Vec<f32>> {
    let mut out = Vec::new();
    for start in (0..frames.frames).step_by(batch.max(1)) {
        let part = frames.slice(start, (start + batch.max(1)).min(frames.frames));
        out.extend(read_back(model(input(&part)?))?);
    }
    Ok(out)
}

/// A model output's values on the host; a failed read-back is an error.
pub fn read_back<const D: usize>(tensor: Tensor<D>) -> Result<Vec<f32>> {
    tensor
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| PipelineError::Other(format!("model output readback: {e:?}")))
}
