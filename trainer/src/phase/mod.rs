//! The three training phases of Alg. 1 (PWKE → LWVQ → policy) behind one trait, and the one loop that
//! runs any of them: resume from the latest checkpoint, the streamed batches, learning-rate schedule,
//! optimiser step with global-norm clipping, per-step metrics and atomic checkpoints. A phase only says
//! what it builds, which columns it reads, its loss, and what happens after the optimiser step.

pub mod lwvq;
pub mod policy;
pub mod pwke;

use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use serde_json::{json, Map, Value};

use crate::checkpoint::{self, CheckpointState};
use crate::context::Context;
use crate::data::{Batch, LoaderPosition, Prefetcher, Wanted};
use crate::error::{Result, TrainError};
use crate::grad_norm::clip_global_norm;
use crate::host::host_f32;
use crate::manifest::Schedule;

/// Which phase: its name in checkpoints, metrics and the manifest's `train.stage`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PhaseKind {
    Pwke,
    Lwvq,
    Policy,
}

impl PhaseKind {
    pub fn name(self) -> &'static str {
        match self {
            PhaseKind::Pwke => "pwke",
            PhaseKind::Lwvq => "lwvq",
            PhaseKind::Policy => "policy",
        }
    }

    /// Offset of the phase's seed from the run's.
    fn index(self) -> u64 {
        match self {
            PhaseKind::Pwke => 0,
            PhaseKind::Lwvq => 1,
            PhaseKind::Policy => 2,
        }
    }
}

/// One training phase.
pub(crate) trait Phase: Sized {
    type Model: Module;
    const KIND: PhaseKind;
    /// The columns its batches need besides the main camera's frames.
    fn wanted(context: &Context) -> Wanted;

    /// Loads what the phase needs from earlier phases (frozen).
    fn prepare(context: &Context) -> Result<Self>;
    /// A fresh model (the device is seeded before this is called).
    fn build(&self, context: &Context) -> Self::Model;
    /// The loss of one batch; the terms it logs go into `terms`.
    fn loss(
        &mut self,
        context: &Context,
        model: &Self::Model,
        batch: &Batch,
        step: usize,
        terms: &mut Map<String, Value>,
    ) -> Result<Tensor<1>>;
    /// Called with the stepped model (codebook EMA, dead-code reset); the identity by default.
    fn after_step(
        &mut self,
        _context: &Context,
        model: Self::Model,
        _step: usize,
        _terms: &mut Map<String, Value>,
    ) -> Result<Self::Model> {
        Ok(model)
    }
    /// Called once the checkpoint of `step` is committed at `dir` (the policy's closed-loop evaluation);
    /// nothing by default.
    fn after_checkpoint(
        &mut self,
        _context: &Context,
        _model: &Self::Model,
        _step: usize,
        _dir: &Path,
    ) -> Result<()> {
        Ok(())
    }
}

/// A loss on the host, for the metrics.
pub(crate) fn scalar(t: &Tensor<1>) -> Result<f64> {
    let values = host_f32(t.clone(), "a loss")?;
    values
        .first()
        .map(|&v| f64::from(v))
        .ok_or_else(|| TrainError::Device("a loss read back empty".into()))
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

fn optimizer(context: &Context) -> ModuleOptimizer {
    // Gradient clipping is global-norm clipping done before the step (`grad_norm.rs`), not Burn's
    // per-parameter rule.
    AdamWConfig::new()
        .with_weight_decay(context.manifest.optimizer.weight_decay)
        .with_epsilon(1e-8)
        .init()
}

/// The metric lines of a phase's log that a resumed run keeps (those up to the checkpoint's step).
fn keep_metrics(path: &Path, steps: usize) -> Result<std::fs::File> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(TrainError::io(path, e)),
    };
    let kept: String = text.lines().take(steps).map(|l| format!("{l}\n")).collect();
    std::fs::write(path, kept).map_err(|e| TrainError::io(path, e))?;
    std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))
}

/// The `loss` of every logged step of a phase's metrics file (none if it has no file yet).
pub(crate) fn read_losses(path: &Path) -> Vec<f64> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|v| v["terms"]["loss"].as_f64())
        .collect()
}

/// One optimiser step's gradients: the loss of `train.accumulation_steps` micro-batches (each divided by
/// their number, so the sum is their mean), their gradients summed; the loss terms averaged. With one
/// micro-batch this is exactly the plain step (nothing is divided or added). Returns the last
/// micro-batch (its position is where the stream resumes), the terms, the loss and the gradients.
fn accumulated_gradients<P: Phase>(
    phase: &mut P,
    context: &Context,
    model: &P::Model,
    prefetch: &mut Prefetcher,
    step: usize,
) -> Result<(Batch, Map<String, Value>, f64, GradientsParams)> {
    let micro_batches = context.manifest.train.accumulation_steps.max(1);
    let mut batch = prefetch.next_batch()?;
    let mut terms = Map::new();
    let loss = phase.loss(context, model, &batch, step, &mut terms)?;
    if micro_batches == 1 {
        let loss_value = scalar(&loss)?;
        let grads = GradientsParams::from_grads(loss.backward(), model);
        return Ok((batch, terms, loss_value, grads));
    }
    let share = 1.0 / micro_batches as f64;
    let mut accumulator = GradientsAccumulator::<P::Model>::new();
    let mut loss_value = 0.0;
    let mut summed: Map<String, Value> = Map::new();
    let mut add_terms = |terms: &Map<String, Value>| {
        for (name, value) in terms {
            if let Some(v) = value.as_f64() {
                let so_far = summed.get(name).and_then(Value::as_f64).unwrap_or(0.0);
                summed.insert(name.clone(), json!(so_far + v * share));
            } else {
                summed.insert(name.clone(), value.clone());
            }
        }
    };
    let mut loss = loss;
    for micro in 0..micro_batches {
        if micro > 0 {
            batch = prefetch.next_batch()?;
            terms = Map::new();
            loss = phase.loss(context, model, &batch, step, &mut terms)?;
        }
        add_terms(&terms);
        let part = loss.clone().mul_scalar(share);
        loss_value += scalar(&part)?;
        accumulator.accumulate(model, GradientsParams::from_grads(part.backward(), model));
    }
    Ok((batch, summed, loss_value, accumulator.grads()))
}

/// What one phase run did: steps, first and last loss.
pub(crate) type PhaseOutcome = (usize, f64, f64);

/// Runs phase `P` to its step count. With `resume`, continues from its latest checkpoint (a finished phase
/// is skipped); without it, existing checkpoints are an error.
pub(crate) fn run_phase<P: Phase>(context: &Context, resume: bool) -> Result<PhaseOutcome> {
    let kind = P::KIND;
    let root = context.checkpoints();
    let steps = context.steps(kind);
    let existing = checkpoint::latest(&root, kind.name())?;
    if existing.is_some() && !resume {
        return Err(TrainError::shards(
            checkpoint::stage_dir(&root, kind.name()),
            "checkpoints exist; pass --resume to continue, or choose another checkpoint_dir",
        ));
    }
    let metrics_path = context
        .manifest
        .output
        .log_dir
        .join(format!("{}.jsonl", kind.name()));
    if let Some((_, state)) = existing.as_ref().filter(|(_, s)| s.finished) {
        tracing::info!(
            "stage {} already finished ({} steps), skipping",
            kind.name(),
            state.step
        );
        let losses = read_losses(&metrics_path);
        return Ok((
            state.step,
            losses.first().copied().unwrap_or(f64::NAN),
            losses.last().copied().unwrap_or(f64::NAN),
        ));
    }
    // Each phase starts from its own seed, so a resumed run builds exactly the modules an uninterrupted one did.
    context
        .device
        .seed(context.manifest.train.seed.wrapping_add(kind.index()));
    let mut phase = P::prepare(context)?;
    let mut model = phase.build(context);
    let (trainable, all) = crate::trainable_record::parameter_counts(&model);
    tracing::info!(
        "stage {}: {trainable} trainable parameters of {all} (checkpoints hold the trainable ones)",
        kind.name()
    );
    let mut optim = optimizer(context);
    let (mut start, mut position) = (0usize, LoaderPosition::default());
    if let Some((dir, state)) = &existing {
        model = crate::trainable_record::load(model, &dir.join("model.bpk"))?;
        optim = optim
            .load(dir.join("optimizer.bpk"))
            .map_err(|e| TrainError::shards(dir, format!("cannot load optimiser state: {e}")))?;
        let window = context.manifest.data.shuffle_episodes;
        if let Some(written) = state.shuffle_episodes.filter(|&w| w != window) {
            return Err(TrainError::shards(
                dir,
                format!(
                    "the checkpoint was written with data.shuffle_episodes = {written}, the manifest says {window}; a resumed run must keep the shuffle window"
                ),
            ));
        }
        context.same_inputs(dir, state)?;
        start = state.step;
        position = state.position;
        tracing::info!("resuming stage {} at step {start}", kind.name());
    }
    let mut metrics = keep_metrics(&metrics_path, start)?;
    let mut prefetch = Prefetcher::start(
        Arc::clone(&context.train),
        context.train_loader(P::wanted(context)),
        position,
        context.manifest.train.loader_threads,
        4,
    );
    let mut losses = read_losses(&metrics_path);
    let clip = f64::from(context.manifest.optimizer.grad_clip);
    let micro_batches = context.manifest.train.accumulation_steps.max(1);
    for step in start..steps {
        let started = Instant::now();
        let lr = learning_rate(
            context.peak_lr(kind),
            step,
            steps,
            context.manifest.optimizer.warmup_steps,
            context.manifest.optimizer.schedule,
        );
        let (batch, mut terms, loss_value, mut grads) =
            accumulated_gradients(&mut phase, context, &model, &mut prefetch, step)?;
        terms.insert("loss".into(), json!(loss_value));
        let grad_norm = clip_global_norm(&model, &mut grads, clip);
        model = optim.step(lr, model, grads);
        model = phase.after_step(context, model, step, &mut terms)?;
        let seconds = started.elapsed().as_secs_f64();
        losses.push(loss_value);
        let line = json!({
            "stage": kind.name(),
            "step": step + 1,
            "lr": lr,
            "grad_norm": grad_norm,
            "terms": terms,
            "samples_per_s": (batch.size * micro_batches) as f64 / seconds.max(1e-9),
        });
        writeln!(metrics, "{line}").map_err(|e| TrainError::io(&metrics_path, e))?;
        let done = step + 1 == steps;
        if done || (step + 1) % context.manifest.output.checkpoint_every.max(1) == 0 {
            metrics
                .sync_all()
                .map_err(|e| TrainError::io(&metrics_path, e))?;
            let dir = checkpoint::begin(&root, kind.name(), step + 1)?;
            crate::trainable_record::save(&model, &dir.join("model.bpk"))?;
            optim
                .save(dir.join("optimizer.bpk"))
                .map_err(|e| TrainError::shards(&dir, format!("cannot save optimiser: {e}")))?;
            checkpoint::commit(
                &root,
                &dir,
                &CheckpointState {
                    stage: kind.name().to_string(),
                    step: step + 1,
                    position: context.train.next(batch.position),
                    finished: done,
                    shuffle_episodes: Some(context.manifest.data.shuffle_episodes),
                    tokenizer_sha256: Some(context.tokenizer.sha256().to_string()),
                    base_weights: context.base_weights.clone(),
                },
            )?;
            phase.after_checkpoint(context, &model, step + 1, &dir)?;
        }
    }
    let first = losses.first().copied().unwrap_or(f64::NAN);
    let last = losses.last().copied().unwrap_or(f64::NAN);
    Ok((steps, first, last))
}
