//! The `train` job: the split, the training stream, and the manifest's phases in order (PWKE → LWVQ →
//! policy, each resumable from its checkpoint), then the loss plot and the evaluation.

use std::sync::Arc;

use deltavla_core::schema::column;

use crate::context::{
    base_weights, device_for, episode_tokens, load_geometry_backbone, load_openvla,
    load_openvla_lm, Context, ModelSpec,
};
use crate::data::{
    record_split, stratified_split, DatasetIndex, EpisodeEntry, SampleStream, StreamShape,
    DEPTH_GRID,
};
use crate::error::{Result, TrainError};
use crate::manifest::{Manifest, StageName};
use crate::model::pwke::LabelMaps;
use crate::phase::lwvq::LwvqPhase;
use crate::phase::policy::PolicyPhase;
use crate::phase::pwke::PwkePhase;
use crate::phase::{run_phase, PhaseKind};
use crate::tokenizer::InstructionTokenizer;

/// What a run did, for the command's summary.
#[derive(Debug, Clone, Default)]
pub struct TrainReport {
    pub stages: Vec<(String, usize, f64, f64)>,
    pub eval: Option<serde_json::Value>,
}

/// Fails unless some stage of the manifest has a checkpoint to resume from (`train --resume`).
pub fn require_checkpoint(manifest: &Manifest) -> Result<()> {
    let root = &manifest.output.checkpoint_dir;
    for kind in [PhaseKind::Pwke, PhaseKind::Lwvq, PhaseKind::Policy] {
        if crate::checkpoint::latest(root, kind.name())?.is_some() {
            return Ok(());
        }
    }
    Err(TrainError::shards(
        root,
        "--resume: no checkpoint here to resume from (pass --resume-or-start to start from the beginning when there is none)",
    ))
}

/// Runs the manifest's stages. With `resume`, each stage continues from its latest checkpoint (a finished
/// stage is skipped); without it, existing checkpoints are an error, so no run is overwritten by accident.
pub fn train(
    manifest: Manifest,
    index: DatasetIndex,
    gap: usize,
    resume: bool,
) -> Result<TrainReport> {
    let split = stratified_split(
        &index.episodes,
        manifest.data.eval_episodes,
        manifest.train.seed,
    );
    std::fs::create_dir_all(&manifest.output.log_dir)
        .map_err(|e| TrainError::io(&manifest.output.log_dir, e))?;
    let tokenizer = crate::context::with_prompt(
        &manifest,
        InstructionTokenizer::load(
            crate::context::instruction_tokenizer(&manifest)?.as_deref(),
            manifest.model.instruction_tokens,
        )?,
    );
    // Every instruction is tokenized before any training: one that does not fit fails now, by name.
    episode_tokens(&index, &index.episodes, &tokenizer)?;
    tracing::info!(
        "instructions{}: {} ({} rows, sha256 {}), {} tokens each",
        if tokenizer.uses_openvla_prompt() {
            " in OpenVLA's prompt"
        } else {
            ""
        },
        tokenizer.name(),
        tokenizer.embedding_rows(),
        &tokenizer.sha256()[..12],
        tokenizer.max_tokens()
    );
    // The run keeps the tokenizer it was trained with (a served policy must use the same one).
    let kept = manifest.output.log_dir.join("tokenizer.json");
    deltavla_core::atomic::write_atomic(&kept, tokenizer.json())
        .map_err(|e| TrainError::io(&kept, e))?;
    record_split(
        &manifest.output.log_dir.join("split.json"),
        &index.episodes,
        &split,
        manifest.train.seed,
    )?;
    let train_episodes: Vec<EpisodeEntry> = split
        .train
        .iter()
        .map(|&i| index.episodes[i].clone())
        .collect();
    let eval_episodes: Vec<EpisodeEntry> = split
        .eval
        .iter()
        .map(|&i| index.episodes[i].clone())
        .collect();
    let action_dim = index.layout.action_dim;
    let semantic_shape = index.layout.semantic_shape.clone().unwrap_or_default();
    let maps = LabelMaps {
        motion_cells: index.layout.mask_cells * index.layout.mask_cells,
        depth_cells: DEPTH_GRID * DEPTH_GRID,
        semantic_cells: semantic_shape.iter().skip(1).product::<usize>(),
        semantic_channels: semantic_shape.first().copied().unwrap_or(0),
    };
    // What `train serve` needs to rebuild these models without the shards.
    crate::run_record::RunRecord::new(&manifest, &index, maps, tokenizer.sha256())?.write()?;
    let labels = index.labels.clone();
    if !labels.motion {
        tracing::warn!("the shards have no motion labels; the PWKE motion decoder is disabled");
    }
    for (label, present) in [
        (column::DEPTH, labels.depth),
        (column::SEMANTICS, labels.semantics),
    ] {
        if present {
            tracing::info!(
            "the shards have {label} labels; the PWKE {label} decoder is trained on them (L_cur)");
        } else {
            tracing::info!("the shards have no {label} labels; that PWKE decoder head is disabled");
        }
    }
    for column in &labels.random_test_columns {
        tracing::warn!(
            "shard column '{column}' was made with RANDOM TEST WEIGHTS; it is not a label"
        );
    }
    tracing::info!(
        "held out {} episode(s) stratified by task (split in {})",
        eval_episodes.len(),
        manifest.output.log_dir.join("split.json").display()
    );
    let device = device_for(manifest.train.backend).autodiff();
    let device = if manifest.train.gradient_checkpointing {
        tracing::info!("gradient checkpointing on: memory-bound activations are recomputed in the backward pass");
        device.gradient_checkpointing()
    } else {
        device
    };
    let geometry = load_geometry_backbone(&manifest, &device)?;
    let base_weights = base_weights(&manifest, geometry.as_ref())?;
    let geometry_backbone = geometry.map(|g| g.encoder);
    let openvla = load_openvla(&manifest, &device)?;
    let openvla_lm = load_openvla_lm(&manifest, &device)?;
    if let Some(lm) = &openvla_lm {
        // The policy embeds instruction tokens with the LM's own embedding: every id must be one of its rows.
        if tokenizer.embedding_rows() - 1 > lm.vocab_size() {
            return Err(TrainError::shards(
                manifest.model.weights.as_deref().unwrap_or(std::path::Path::new("")),
                format!(
                    "the instruction tokenizer {} has {} tokens, more than the language model's {} embedding rows; use the checkpoint's own tokenizer.json",
                    tokenizer.name(),
                    tokenizer.embedding_rows() - 1,
                    lm.vocab_size()
                ),
            ));
        }
    }
    let shape = StreamShape {
        // The stream yields micro-batches; each optimiser step takes `accumulation_steps` of them.
        batch_size: manifest.train.batch_size / manifest.train.accumulation_steps.max(1),
        seed: manifest.train.seed,
        window: manifest.data.shuffle_episodes,
        gap,
        chunk: manifest.data.chunk,
        action_dim,
    };
    let train = SampleStream::new(
        train_episodes.iter().map(|e| e.frames).collect(),
        episode_tokens(&index, &train_episodes, &tokenizer)?,
        shape,
    );
    let context = Context {
        spec: ModelSpec {
            device,
            geometry_backbone,
            base_weights,
            openvla,
            openvla_lm,
            labels,
            action_dim,
            state_dim: index.layout.state_dim,
            maps,
            manifest,
            tokenizer: Arc::new(tokenizer),
        },
        index: Arc::new(index),
        train_episodes: Arc::new(train_episodes),
        eval_episodes,
        train: Arc::new(train),
    };
    if context.train.samples() == 0 {
        return Err(TrainError::shards(
            &context.manifest.data.shards[0],
            "no training samples (episodes shorter than the gap?)",
        ));
    }
    let stages = match context.manifest.train.stage {
        // Without LWVQ (Table V) there is no variation to learn, so its phase is skipped.
        StageName::All if !context.manifest.ablation.lwvq => {
            vec![PhaseKind::Pwke, PhaseKind::Policy]
        }
        StageName::All => vec![PhaseKind::Pwke, PhaseKind::Lwvq, PhaseKind::Policy],
        StageName::Pwke => vec![PhaseKind::Pwke],
        StageName::Lwvq => vec![PhaseKind::Lwvq],
        StageName::Policy => vec![PhaseKind::Policy],
    };
    let mut report = TrainReport::default();
    for stage in stages {
        let (steps, first, last) = match stage {
            PhaseKind::Pwke => run_phase::<PwkePhase>(&context, resume)?,
            PhaseKind::Lwvq => run_phase::<LwvqPhase>(&context, resume)?,
            PhaseKind::Policy => run_phase::<PolicyPhase>(&context, resume)?,
        };
        report
            .stages
            .push((stage.name().to_string(), steps, first, last));
    }
    crate::plot::plot_losses(&context.manifest.output.log_dir)?;
    if context.manifest.train.stage == StageName::All
        || context.manifest.train.stage == StageName::Policy
    {
        report.eval = Some(crate::evaluate::evaluate(&context)?);
    }
    Ok(report)
}
