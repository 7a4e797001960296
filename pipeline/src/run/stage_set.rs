//! The run's stages: the registry built from the options (the label models on the GPU when one is there),
//! logged, and described in the data card — the ones that ran and the ones that were skipped, and why.

use deltavla_kernels::GpuDevice;

use crate::card::StageRecord;
use crate::error::{PipelineError, Result};
use crate::orientation::CANONICAL_ORIENTATION;
use crate::shards::ShardLayout;
use crate::stages::{StageSet, StageSetup};

use super::{ModelBackend, RunOptions};

/// Builds the stage set for `options`; the label models run where `--model-backend` says (see
/// [`model_device`]).
pub(super) fn plan_stages(options: &RunOptions, gpu: Option<&GpuDevice>) -> Result<StageSet> {
    let (model_device, model_device_name) = model_device(options.model_backend, gpu)?;
    tracing::info!("label models on {model_device_name}");
    let set = StageSet::plan(&StageSetup {
        weights: options.weights.as_deref(),
        motion: &options.motion,
        tracker: options.tracker,
        semantics: options.semantics,
        depth_batch: options.depth_batch,
        model_device: &model_device,
        model_device_name: &model_device_name,
    })?;
    for stage in &set.stages {
        let provenance = stage.provenance();
        tracing::info!("stage {}: {}", stage.name(), provenance.producer);
        if provenance.is_random_test_weights() {
            tracing::warn!(
                "the {} column comes from RANDOM TEST WEIGHTS and is not a label",
                stage.name()
            );
        }
    }
    for skipped in &set.skipped {
        tracing::info!("stage {} skipped: {}", skipped.name, skipped.reason);
    }
    Ok(set)
}

/// The Burn device the label models run on, and its name as the stages record it. `wgpu` is Burn's wgpu
/// backend on the engine's own wgpu device (the adapter `--device` chose, shared with our kernels); `auto`
/// takes it only on a real GPU, since on a software adapter Burn's CPU backend is far faster.
pub(super) fn model_device(
    choice: ModelBackend,
    gpu: Option<&GpuDevice>,
) -> Result<(burn::tensor::Device, String)> {
    let flex = || (burn::tensor::Device::flex(), "burn-flex (CPU)".to_string());
    let wgpu = |gpu: &GpuDevice| -> Result<_> {
        Ok((
            gpu.burn_device()?,
            format!("burn-wgpu ({})", gpu.adapter.name),
        ))
    };
    match (choice, gpu) {
        (ModelBackend::Flex, _) => Ok(flex()),
        (ModelBackend::Auto, Some(gpu)) if !gpu.is_software() => wgpu(gpu),
        (ModelBackend::Auto, _) => Ok(flex()),
        (ModelBackend::Wgpu, Some(gpu)) => wgpu(gpu),
        (ModelBackend::Wgpu, None) => Err(PipelineError::Other(
            "--model-backend wgpu needs --engine wgpu: the models run on the adapter the engine opens (--device)"
                .into(),
        )),
    }
}

/// The card's stage records: ingest, every stage that ran (with the columns it wrote), every skipped one.
pub(super) fn stage_records(set: &StageSet, layout: &ShardLayout) -> Vec<StageRecord> {
    let mut records = vec![StageRecord {
        name: "ingest".into(),
        status: "ran".into(),
        version: Some(1),
        inputs: vec!["source files".into()],
        outputs: vec!["episodes (frames per camera, state, actions, instruction)".into()],
        params: serde_json::json!({"orientation": CANONICAL_ORIENTATION, "validation": "frame counts, sizes, finite actions/state, non-empty instruction"}),
        reason: None,
    }];
    for stage in &set.stages {
        records.push(StageRecord {
            name: stage.name().into(),
            status: "ran".into(),
            version: Some(stage.version()),
            inputs: stage.inputs().iter().map(|i| i.describe()).collect(),
            outputs: layout
                .label_columns
                .iter()
                .filter(|(_, provenance)| provenance.stage == stage.name())
                .map(|(spec, _)| spec.name.to_string())
                .collect(),
            params: stage.params(),
            reason: None,
        });
    }
    for skipped in &set.skipped {
        records.push(StageRecord {
            name: skipped.name.into(),
            status: "skipped".into(),
            version: None,
            inputs: Vec::new(),
            outputs: Vec::new(),
            params: serde_json::Value::Null,
            reason: Some(skipped.reason.clone()),
        });
    }
    records
}
