//! The three training stages of Alg. 1 (PWKE → LWVQ → policy), each resumable from its checkpoint, with
//! per-step metrics (JSONL), a loss plot and an evaluation on held-out episodes.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use deltavla_core::round6;
use deltavla_core::schema::column;
use serde_json::json;

use crate::checkpoint::{self, CheckpointState};
use crate::data::{
    read_episode, record_split, stratified_split, Batch, DatasetIndex, EpisodeEntry, EpisodeLoader,
    LabelsPresent, LoaderPosition, Prefetcher, SampleStream, StreamShape, Wanted, DEPTH_CELLS,
};
use crate::error::{Result, TrainError};
use crate::grad_norm::clip_global_norm;
use crate::host::host_f32;
use crate::manifest::{Backend, Manifest, Schedule, StageName, VariationKind};
use crate::model::lwvq::{Lwvq, MODALITIES};
use crate::model::policy::Policy;
use crate::model::pwke::{Backbone, Pwke, WorldKnowledge};
use crate::reduce::mean_all;
use crate::tokenizer::{tokenize, MAX_TOKENS, VOCAB};
use deltavla_models::DinoV2;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Pwke,
    Lwvq,
    Policy,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Stage::Pwke => "pwke",
            Stage::Lwvq => "lwvq",
            Stage::Policy => "policy",
        }
    }

    fn index(self) -> u64 {
        match self {
            Stage::Pwke => 0,
            Stage::Lwvq => 1,
            Stage::Policy => 2,
        }
    }
}

/// What a run did, for the command's summary.
#[derive(Debug, Clone, Default)]
pub struct TrainReport {
    pub stages: Vec<(String, usize, f64, f64)>,
    pub eval: Option<serde_json::Value>,
}

struct Context {
    manifest: Manifest,
    device: Device,
    index: Arc<DatasetIndex>,
    /// The training episodes (the stream's episode list) and the held-out ones.
    train_episodes: Arc<Vec<EpisodeEntry>>,
    eval_episodes: Vec<EpisodeEntry>,
    train: Arc<SampleStream>,
    labels: LabelsPresent,
    action_dim: usize,
    mask_cells: usize,
    /// Width of the semantic targets (the SAM features' channels), 0 without semantic labels.
    semantic_dim: usize,
    /// The DINOv2 encoder named by `model.geometry_backbone`, loaded once.
    geometry_backbone: Option<DinoV2>,
}

fn device_for(backend: Backend) -> Device {
    match backend {
        Backend::Cpu => Device::flex(),
        Backend::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
    }
}

fn images(batch: &Batch, later: bool, size: usize, device: &Device) -> Tensor<4> {
    let data = if later {
        &batch.images_tn
    } else {
        &batch.images_t
    };
    Tensor::from_data(
        TensorData::new(data.clone(), [batch.size, 3, size, size]),
        device,
    )
}

fn tokens(batch: &Batch, device: &Device) -> Tensor<2, Int> {
    let values: Vec<i64> = batch.tokens.iter().map(|&t| i64::from(t)).collect();
    Tensor::from_data(TensorData::new(values, [batch.size, MAX_TOKENS]), device)
}

fn scalar(t: &Tensor<1>) -> Result<f64> {
    let values = host_f32(t.clone(), "a loss")?;
    values
        .first()
        .map(|&v| f64::from(v))
        .ok_or_else(|| TrainError::Device("a loss read back empty".into()))
}

/// The instruction tokens of each episode, in order.
fn episode_tokens(episodes: &[EpisodeEntry]) -> Vec<Vec<u32>> {
    episodes
        .iter()
        .map(|e| tokenize(&e.instruction, VOCAB, MAX_TOKENS))
        .collect()
}

/// Reads episode `i` of `episodes` (the columns `wanted`, frames at `size`²).
fn episode_loader(
    index: &Arc<DatasetIndex>,
    episodes: &Arc<Vec<EpisodeEntry>>,
    size: usize,
    wanted: Wanted,
) -> EpisodeLoader {
    let (index, episodes) = (Arc::clone(index), Arc::clone(episodes));
    Arc::new(move |i| read_episode(&index, &episodes[i], size, wanted))
}

/// Learning rate at `step`: linear warm-up, then the schedule down to 10 % of the peak.
fn learning_rate(peak: f64, step: usize, steps: usize, warmup: usize, schedule: Schedule) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let progress = (step - warmup) as f64 / (steps.saturating_sub(warmup)).max(1) as f64;
    let floor = 0.1 * peak;
    match schedule {
        Schedule::Constant => peak,
        Schedule::Linear => peak - (peak - floor) * progress,
        Schedule::Cosine => {
            floor + 0.5 * (peak - floor) * (1.0 + (std::f64::consts::PI * progress).cos())
        }
    }
}

fn optimizer(manifest: &Manifest) -> ModuleOptimizer {
    let o = &manifest.optimizer;
    // Gradient clipping is global-norm clipping done before the step (`grad_norm.rs`), not Burn's
    // per-parameter rule.
    AdamWConfig::new()
        .with_weight_decay(o.weight_decay)
        .with_epsilon(1e-8)
        .init()
}

/// Host-side corruption of prior labels (the paper's noise ablation): each cell flips with probability p,
/// drawn from a stream of (seed, step), so it is reproducible.
fn corrupt(mask: &mut [f32], p: f32, seed: u64, step: usize) {
    if p <= 0.0 {
        return;
    }
    let mut state = seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5DEE_CE66;
    for cell in mask {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        if ((state >> 40) as f32 / (1u64 << 24) as f32) < p {
            *cell = 1.0 - *cell;
        }
    }
}

impl Context {
    fn steps(&self, stage: Stage) -> usize {
        let t = &self.manifest.train;
        match stage {
            Stage::Pwke => t.pwke_steps,
            Stage::Lwvq => t.lwvq_steps,
            Stage::Policy => t.policy_steps,
        }
    }

    fn peak_lr(&self, stage: Stage) -> f64 {
        match stage {
            Stage::Lwvq => self.manifest.optimizer.lwvq_lr,
            _ => self.manifest.optimizer.lr,
        }
    }

    fn new_pwke(&self) -> Pwke {
        let m = &self.manifest;
        Pwke::new(
            &m.model,
            &m.ablation,
            m.data.image_size,
            self.mask_cells,
            DEPTH_CELLS * DEPTH_CELLS,
            self.semantic_dim,
            self.geometry_backbone
                .as_ref()
                .map(|encoder| Backbone::new(encoder.clone(), m.model.dim, &self.device)),
            &self.device,
        )
    }

    fn new_lwvq(&self) -> Lwvq {
        Lwvq::new(&self.manifest.model, &self.manifest.ablation, &self.device)
    }

    fn new_policy(&self) -> Policy {
        let m = &self.manifest;
        Policy::new(
            &m.model,
            &m.ablation,
            m.data.chunk,
            self.action_dim,
            &self.device,
        )
    }

    fn checkpoints(&self) -> PathBuf {
        self.manifest.output.checkpoint_dir.clone()
    }

    /// Loads the finished checkpoint of an earlier stage (frozen), or fails naming what is missing.
    fn frozen<M: Module>(&self, stage: Stage, fresh: M) -> Result<M> {
        match checkpoint::latest(&self.checkpoints(), stage.name())? {
            Some((dir, state)) if state.finished => fresh
                .try_load_file(dir.join("model.bpk"))
                .map(|m| m.valid())
                .map_err(|e| {
                    TrainError::shards(
                        dir,
                        format!("cannot load the {} checkpoint: {e}", stage.name()),
                    )
                }),
            _ => Err(TrainError::shards(
                self.checkpoints().join(stage.name()),
                format!(
                    "stage {} needs the finished {} checkpoint; run that stage first",
                    stage.name(),
                    stage.name()
                ),
            )),
        }
    }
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
    let mask_cells = index.layout.mask_cells * index.layout.mask_cells;
    let semantic_dim = index
        .layout
        .semantic_shape
        .as_ref()
        .and_then(|s| s.first().copied())
        .unwrap_or(0);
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
    let geometry_backbone = match &manifest.model.geometry_backbone {
        Some(path) => {
            let located = deltavla_models::load_depth_anything(path, &device)
                .map_err(|e| TrainError::shards(path, e.to_string()))?
                .ok_or_else(|| TrainError::shards(path, "holds no Depth-Anything V2 weights"))?;
            tracing::info!(
                "geometry encoder on the frozen DINOv2 of {} ({}, {} blocks, width {}; licence {})",
                located.file_name,
                located.config.encoder_name,
                located.config.encoder.depth,
                located.config.encoder.dim,
                located.licence
            );
            if located.random_test_weights {
                tracing::warn!("the geometry backbone has RANDOM TEST WEIGHTS");
            }
            Some(located.model.encoder().clone())
        }
        None => None,
    };
    let shape = StreamShape {
        batch_size: manifest.train.batch_size,
        seed: manifest.train.seed,
        window: manifest.data.shuffle_episodes,
        gap,
        chunk: manifest.data.chunk,
        action_dim,
    };
    let train = SampleStream::new(
        train_episodes.iter().map(|e| e.frames).collect(),
        episode_tokens(&train_episodes),
        shape,
    );
    let context = Context {
        device,
        geometry_backbone,
        index: Arc::new(index),
        train_episodes: Arc::new(train_episodes),
        eval_episodes,
        train: Arc::new(train),
        labels,
        action_dim,
        mask_cells,
        semantic_dim,
        manifest,
    };
    if context.train.samples() == 0 {
        return Err(TrainError::shards(
            &context.manifest.data.shards[0],
            "no training samples (episodes shorter than the gap?)",
        ));
    }
    let stages = match context.manifest.train.stage {
        StageName::All => vec![Stage::Pwke, Stage::Lwvq, Stage::Policy],
        StageName::Pwke => vec![Stage::Pwke],
        StageName::Lwvq => vec![Stage::Lwvq],
        StageName::Policy => vec![Stage::Policy],
    };
    let mut report = TrainReport::default();
    for stage in stages {
        let (steps, first, last) = run_stage(&context, stage, resume)?;
        report
            .stages
            .push((stage.name().to_string(), steps, first, last));
    }
    crate::plot::plot_losses(&context.manifest.output.log_dir)?;
    if context.manifest.train.stage == StageName::All
        || context.manifest.train.stage == StageName::Policy
    {
        report.eval = Some(evaluate(&context)?);
    }
    Ok(report)
}

/// The metric lines of a stage's log that a resumed run keeps (those up to the checkpoint's step).
fn keep_metrics(path: &Path, steps: usize) -> Result<std::fs::File> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let kept: String = text.lines().take(steps).map(|l| format!("{l}\n")).collect();
    std::fs::write(path, kept).map_err(|e| TrainError::io(path, e))?;
    std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))
}

fn run_stage(context: &Context, stage: Stage, resume: bool) -> Result<(usize, f64, f64)> {
    let root = context.checkpoints();
    let steps = context.steps(stage);
    let existing = checkpoint::latest(&root, stage.name())?;
    if existing.is_some() && !resume {
        return Err(TrainError::shards(
            checkpoint::stage_dir(&root, stage.name()),
            "checkpoints exist; pass --resume to continue, or choose another checkpoint_dir",
        ));
    }
    // Each stage starts from its own seed, so a resumed run builds exactly the modules an uninterrupted one did.
    context
        .device
        .seed(context.manifest.train.seed.wrapping_add(stage.index()));
    let pwke_frozen = if stage == Stage::Pwke {
        None
    } else {
        Some(context.frozen(Stage::Pwke, context.new_pwke())?)
    };
    let lwvq_frozen = if stage == Stage::Policy {
        Some(context.frozen(Stage::Lwvq, context.new_lwvq())?)
    } else {
        None
    };
    let mut optim = optimizer(&context.manifest);
    let (mut start, mut position) = (0usize, LoaderPosition::default());
    let metrics_path = context
        .manifest
        .output
        .log_dir
        .join(format!("{}.jsonl", stage.name()));
    // One model per stage run; the size difference between the variants costs nothing.
    #[allow(clippy::large_enum_variant)]
    enum Trained {
        Pwke(Pwke),
        Lwvq(Lwvq),
        Policy(Policy),
    }
    let mut model = match stage {
        Stage::Pwke => Trained::Pwke(context.new_pwke()),
        Stage::Lwvq => Trained::Lwvq(context.new_lwvq()),
        Stage::Policy => Trained::Policy(context.new_policy()),
    };
    if let Some((dir, state)) = &existing {
        if state.finished {
            tracing::info!(
                "stage {} already finished ({} steps), skipping",
                stage.name(),
                state.step
            );
            let losses = read_losses(&metrics_path);
            return Ok((
                state.step,
                losses.first().copied().unwrap_or(f64::NAN),
                losses.last().copied().unwrap_or(f64::NAN),
            ));
        }
        let load = |e: burn::store::RecordError| {
            TrainError::shards(dir, format!("cannot load checkpoint: {e}"))
        };
        model = match model {
            Trained::Pwke(m) => {
                Trained::Pwke(m.try_load_file(dir.join("model.bpk")).map_err(load)?)
            }
            Trained::Lwvq(m) => {
                Trained::Lwvq(m.try_load_file(dir.join("model.bpk")).map_err(load)?)
            }
            Trained::Policy(m) => {
                Trained::Policy(m.try_load_file(dir.join("model.bpk")).map_err(load)?)
            }
        };
        optim = optim
            .load(dir.join("optimizer.bpk"))
            .map_err(|e| TrainError::shards(dir, format!("cannot load optimiser state: {e}")))?;
        let window = context.manifest.data.shuffle_episodes;
        if state.shuffle_episodes.is_some_and(|w| w != window) {
            return Err(TrainError::shards(
                dir,
                format!(
                    "the checkpoint was written with data.shuffle_episodes = {}, the manifest says {window}; a resumed run must keep the shuffle window",
                    state.shuffle_episodes.unwrap_or(0)
                ),
            ));
        }
        start = state.step;
        position = state.position;
        tracing::info!("resuming stage {} at step {start}", stage.name());
    }
    let mut metrics = keep_metrics(&metrics_path, start)?;
    let t = &context.manifest.train;
    // Each phase reads only the columns it uses: PWKE its targets, the policy the actions.
    let wanted = Wanted {
        labels: stage == Stage::Pwke,
        actions: stage == Stage::Policy,
    };
    let mut prefetch = Prefetcher::start(
        Arc::clone(&context.train),
        episode_loader(
            &context.index,
            &context.train_episodes,
            context.manifest.data.image_size,
            wanted,
        ),
        position,
        t.loader_threads,
        4,
    );
    let size = context.manifest.data.image_size;
    let device = context.device.clone();
    let mut losses = read_losses(&metrics_path);
    for step in start..steps {
        let started = Instant::now();
        let batch = prefetch.next_batch()?;
        let next_position = context.train.next(batch.position);
        let lr = learning_rate(
            context.peak_lr(stage),
            step,
            steps,
            context.manifest.optimizer.warmup_steps,
            context.manifest.optimizer.schedule,
        );
        let (images_t, tokens_t) = (
            images(&batch, false, size, &device),
            tokens(&batch, &device),
        );
        let mut terms = serde_json::Map::new();
        let clip = f64::from(context.manifest.optimizer.grad_clip);
        let grad_norm;
        model = match model {
            Trained::Pwke(m) => {
                let knowledge = m.forward(images_t, tokens_t);
                let cells = context.mask_cells;
                let mut parts: Vec<Tensor<1>> = Vec::new();
                if context.labels.motion && cells > 0 {
                    let mut target = batch.mask_t.clone().ok_or_else(|| {
                        TrainError::Loader("a PWKE batch came without its motion masks".into())
                    })?;
                    corrupt(
                        &mut target,
                        context.manifest.ablation.prior_noise,
                        t.seed,
                        step,
                    );
                    let target = Tensor::<2>::from_data(
                        TensorData::new(target, [batch.size, cells]),
                        &device,
                    );
                    let l = mean_all((m.decode_motion(&knowledge) - target).powi_scalar(2));
                    terms.insert("l_cur_motion".into(), json!(scalar(&l)?));
                    parts.push(l);
                }
                if let (true, Some(depth)) = (context.labels.depth, &batch.depth_t) {
                    let n = DEPTH_CELLS * DEPTH_CELLS;
                    let target = Tensor::<2>::from_data(
                        TensorData::new(depth.clone(), [batch.size, n]),
                        &device,
                    );
                    let l = mean_all((m.decode_depth(&knowledge) - target).powi_scalar(2));
                    terms.insert("l_cur_depth".into(), json!(scalar(&l)?));
                    parts.push(l);
                }
                if let (true, Some(semantics)) = (context.labels.semantics, &batch.semantics_t) {
                    let c = context.semantic_dim;
                    let target = Tensor::<2>::from_data(
                        TensorData::new(semantics.clone(), [batch.size, c]),
                        &device,
                    );
                    let l = mean_all((m.decode_semantics(&knowledge) - target).powi_scalar(2));
                    terms.insert("l_cur_semantics".into(), json!(scalar(&l)?));
                    parts.push(l);
                }
                // No prior labels at all: keep the graph alive with a zero loss on the tokens.
                let loss = parts
                    .into_iter()
                    .reduce(|a, b| a + b)
                    .unwrap_or_else(|| mean_all(knowledge.region.clone()).mul_scalar(0.0));
                terms.insert("loss".into(), json!(scalar(&loss)?));
                let mut grads = GradientsParams::from_grads(loss.backward(), &m);
                grad_norm = clip_global_norm(&m, &mut grads, clip);
                Trained::Pwke(optim.step(lr, m, grads))
            }
            Trained::Lwvq(m) => {
                let pwke = pwke_frozen
                    .as_ref()
                    .ok_or_else(|| TrainError::shards(&root, "PWKE missing"))?;
                let (now, later) =
                    frozen_knowledge(pwke, &batch, size, &device, &context.manifest.ablation);
                let mut total: Option<Tensor<1>> = None;
                let mut all_terms = Vec::with_capacity(MODALITIES.len());
                for (i, name) in MODALITIES.iter().enumerate() {
                    let vq = m.terms(i, &detached(&now, &device), &detached(&later, &device))?;
                    let commitment = vq.commitment.clone().mul_scalar(t.commitment_beta);
                    // Under EMA the codebook follows its assignments instead of the codebook loss.
                    let loss = if t.codebook_ema_decay.is_some() {
                        vq.reconstruction.clone() + commitment
                    } else {
                        vq.reconstruction.clone() + vq.codebook.clone() + commitment
                    };
                    let usage = codebook_usage(&vq.indices, m.codebook_size());
                    terms.insert(
                        format!("{name}_reconstruction"),
                        json!(scalar(&vq.reconstruction)?),
                    );
                    terms.insert(format!("{name}_codebook"), json!(scalar(&vq.codebook)?));
                    terms.insert(format!("{name}_perplexity"), json!(usage.1));
                    terms.insert(format!("{name}_codes_used"), json!(usage.0));
                    total = Some(match total {
                        Some(t) => t + loss,
                        None => loss,
                    });
                    all_terms.push(vq);
                }
                let loss = total.ok_or_else(|| TrainError::shards(&root, "no modality"))?;
                terms.insert("loss".into(), json!(scalar(&loss)?));
                let mut grads = GradientsParams::from_grads(loss.backward(), &m);
                grad_norm = clip_global_norm(&m, &mut grads, clip);
                let mut m = optim.step(lr, m, grads);
                if let Some(decay) = t.codebook_ema_decay {
                    for (i, vq) in all_terms.iter().enumerate() {
                        m = m.ema_update(i, vq, decay, t.codebook_ema_eps)?;
                    }
                }
                let every = t.codebook_reset_every;
                if every > 0 && (step + 1) % every == 0 {
                    for (i, vq) in all_terms.iter().enumerate() {
                        let (next, reset) = m.reset_dead_codes(i, vq)?;
                        m = next;
                        terms.insert(format!("{}_codes_reset", MODALITIES[i]), json!(reset.len()));
                    }
                }
                Trained::Lwvq(m)
            }
            Trained::Policy(m) => {
                let pwke = pwke_frozen
                    .as_ref()
                    .ok_or_else(|| TrainError::shards(&root, "PWKE missing"))?;
                let lwvq = lwvq_frozen
                    .as_ref()
                    .ok_or_else(|| TrainError::shards(&root, "LWVQ missing"))?;
                let (now, later) =
                    frozen_knowledge(pwke, &batch, size, &device, &context.manifest.ablation);
                let targets = variation_targets(
                    lwvq,
                    &now,
                    &later,
                    context.manifest.ablation.variation,
                    context.manifest.model.variation_tokens,
                )?;
                let (actions, variation) = m.forward(&detached(&now, &device), tokens_t);
                let chunk = context.manifest.data.chunk;
                let target_actions = Tensor::<3>::from_data(
                    TensorData::new(
                        batch.actions.clone(),
                        [batch.size, chunk, context.action_dim],
                    ),
                    &device,
                );
                let l_act = mean_all((actions - target_actions).abs());
                let l_var = mean_all((variation - Tensor::from_inner(targets)).powi_scalar(2));
                let loss = l_act.clone() + l_var.clone().mul_scalar(f64::from(t.lambda_var));
                terms.insert("l_act".into(), json!(scalar(&l_act)?));
                terms.insert("l_var".into(), json!(scalar(&l_var)?));
                terms.insert("loss".into(), json!(scalar(&loss)?));
                let mut grads = GradientsParams::from_grads(loss.backward(), &m);
                grad_norm = clip_global_norm(&m, &mut grads, clip);
                Trained::Policy(optim.step(lr, m, grads))
            }
        };
        let seconds = started.elapsed().as_secs_f64();
        losses.push(terms["loss"].as_f64().unwrap_or(f64::NAN));
        let line = json!({
            "stage": stage.name(),
            "step": step + 1,
            "lr": lr,
            "grad_norm": grad_norm,
            "terms": terms,
            "samples_per_s": batch.size as f64 / seconds.max(1e-9),
        });
        writeln!(metrics, "{line}").map_err(|e| TrainError::io(&metrics_path, e))?;
        let done = step + 1 == steps;
        if done || (step + 1) % context.manifest.output.checkpoint_every.max(1) == 0 {
            metrics
                .sync_all()
                .map_err(|e| TrainError::io(&metrics_path, e))?;
            let dir = checkpoint::begin(&root, stage.name(), step + 1)?;
            let save = |e: burn::store::RecordError| {
                TrainError::shards(&dir, format!("cannot save checkpoint: {e}"))
            };
            match &model {
                Trained::Pwke(m) => m.clone().save_file(dir.join("model.bpk")).map_err(save)?,
                Trained::Lwvq(m) => m.clone().save_file(dir.join("model.bpk")).map_err(save)?,
                Trained::Policy(m) => m.clone().save_file(dir.join("model.bpk")).map_err(save)?,
            }
            optim
                .save(dir.join("optimizer.bpk"))
                .map_err(|e| TrainError::shards(&dir, format!("cannot save optimiser: {e}")))?;
            checkpoint::commit(
                &root,
                &dir,
                &CheckpointState {
                    stage: stage.name().to_string(),
                    step: step + 1,
                    position: next_position,
                    finished: done,
                    shuffle_episodes: Some(context.manifest.data.shuffle_episodes),
                },
            )?;
        }
    }
    let first = losses.first().copied().unwrap_or(f64::NAN);
    let last = losses.last().copied().unwrap_or(f64::NAN);
    Ok((steps, first, last))
}

/// The frozen PWKE's world knowledge at t and t+n (no gradient), with the cue ablations applied.
fn frozen_knowledge(
    pwke: &Pwke,
    batch: &Batch,
    size: usize,
    device: &Device,
    ablation: &crate::manifest::AblationConfig,
) -> (WorldKnowledge, WorldKnowledge) {
    let plain = device.clone().without_autodiff();
    let words = tokens(batch, &plain);
    let now = pwke
        .forward(images(batch, false, size, &plain), words.clone())
        .with_cues(ablation);
    let later = pwke
        .forward(images(batch, true, size, &plain), words)
        .with_cues(ablation);
    (now, later)
}

/// Frozen-stage outputs re-enter the autodiff device as constants.
fn detached(knowledge: &WorldKnowledge, device: &Device) -> WorldKnowledge {
    let lift = |t: &Tensor<3>| Tensor::<3>::from_data(t.to_data(), device);
    WorldKnowledge {
        region: lift(&knowledge.region),
        semantic: lift(&knowledge.semantic),
        depth: lift(&knowledge.depth),
    }
}

/// The policy's variation targets `[B, 3·V, C']` in its order (semantic, depth, region).
fn variation_targets(
    lwvq: &Lwvq,
    now: &WorldKnowledge,
    later: &WorldKnowledge,
    kind: VariationKind,
    tokens: usize,
) -> Result<Tensor<3>> {
    let order = [1usize, 2, 0];
    let parts: Vec<Tensor<3>> = match kind {
        VariationKind::Latent => {
            let all = lwvq.targets(now, later)?;
            order.iter().map(|&m| all[m].clone()).collect()
        }
        VariationKind::Continuous => order
            .iter()
            .map(|&m| lwvq.encode(m, now, later).detach())
            .collect(),
        VariationKind::Future => {
            let modality = [&later.region, &later.semantic, &later.depth];
            order
                .iter()
                .map(|&m| {
                    let [b, _, d] = modality[m].dims();
                    modality[m].clone().mean_dim(1).expand([b, tokens, d])
                })
                .collect()
        }
    };
    Ok(Tensor::cat(parts, 1))
}

/// Codes used and perplexity (exp of the assignment entropy) of one batch's assignments.
fn codebook_usage(indices: &[u32], codes: usize) -> (usize, f64) {
    let usage = deltavla_kernels::vq::codebook_usage(indices, codes);
    (usage.used, round6(usage.perplexity))
}

/// The `loss` of every logged step of a stage's metrics file.
pub(crate) fn read_losses(path: &Path) -> Vec<f64> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["terms"]["loss"].as_f64())
        .collect()
}

/// Action L1 per dimension on the held-out episodes, inference latency (batch of 1) and actions/s. The
/// episodes are read one at a time, so evaluation memory is one episode's.
fn evaluate(context: &Context) -> Result<serde_json::Value> {
    if context.eval_episodes.is_empty() {
        return Ok(
            json!({"note": "no held-out episodes (data.eval_episodes = 0 or only one episode)"}),
        );
    }
    let pwke = context.frozen(Stage::Pwke, context.new_pwke())?;
    let policy = context.frozen(Stage::Policy, context.new_policy())?;
    let device = context.device.clone().without_autodiff();
    let (size, chunk, dim) = (
        context.manifest.data.image_size,
        context.manifest.data.chunk,
        context.action_dim,
    );
    let episodes = Arc::new(context.eval_episodes.clone());
    let tokens_of = episode_tokens(&episodes);
    let read = episode_loader(
        &context.index,
        &episodes,
        size,
        Wanted {
            labels: false,
            actions: true,
        },
    );
    let mut error = vec![0f64; dim];
    let (mut count, mut samples) = (0usize, 0usize);
    let mut seconds = 0f64;
    for (e, entry) in episodes.iter().enumerate() {
        let episode = read(e)?;
        for t in 0..entry.frames.saturating_sub(context.train.shape().gap) {
            let batch = context.train.assemble(
                std::iter::once((&episode, tokens_of[e].as_slice(), t)),
                LoaderPosition::default(),
            );
            let started = Instant::now();
            let knowledge = pwke
                .forward(
                    images(&batch, false, size, &device),
                    tokens(&batch, &device),
                )
                .with_cues(&context.manifest.ablation);
            let (actions, _) = policy.forward(&knowledge, tokens(&batch, &device));
            let predicted = host_f32(actions, "the evaluated actions")?;
            seconds += started.elapsed().as_secs_f64();
            for (k, (p, t)) in predicted.iter().zip(&batch.actions).enumerate() {
                error[k % dim] += f64::from((p - t).abs());
            }
            count += chunk;
            samples += 1;
        }
    }
    let result = json!({
        "episodes": episodes.len(),
        "samples": samples,
        "action_l1_per_dim": error.iter().map(|e| round6(e / count.max(1) as f64)).collect::<Vec<_>>(),
        "latency_ms_per_inference": 1e3 * seconds / samples.max(1) as f64,
        "actions_per_s": (samples * chunk) as f64 / seconds.max(1e-9),
    });
    let path = context.manifest.output.log_dir.join("eval.json");
    let text = serde_json::to_string_pretty(&result)
        .map_err(|e| TrainError::shards(&path, e.to_string()))?;
    deltavla_core::atomic::write_atomic(&path, format!("{text}\n").as_bytes())
        .map_err(|e| TrainError::io(&path, e))?;
    Ok(result)
}
