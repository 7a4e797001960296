//! Evaluation on the held-out episodes: action L1 per dimension, inference latency (batch of 1) and
//! actions/s, written to `<log_dir>/eval.json`.

use std::sync::Arc;
use std::time::Instant;

use deltavla_core::round6;
use serde_json::json;

use crate::context::{
    episode_loader, episode_tokens, extras, images, instruction_lengths, tokens, Context,
};
use crate::data::{LoaderPosition, Wanted};
use crate::error::{Result, TrainError};
use crate::host::host_f32;
use crate::phase::PhaseKind;

/// Action L1 per dimension on the held-out episodes, inference latency (batch of 1) and actions/s. The
/// episodes are read one at a time, so evaluation memory is one episode's.
pub(crate) fn evaluate(context: &Context) -> Result<serde_json::Value> {
    if context.eval_episodes.is_empty() {
        return Ok(
            json!({"note": "no held-out episodes (data.eval_episodes = 0 or only one episode)"}),
        );
    }
    let pwke = context.frozen(PhaseKind::Pwke, context.new_pwke())?;
    let policy = context.frozen(PhaseKind::Policy, context.new_policy())?;
    let device = context.device.clone().without_autodiff();
    let (size, chunk, dim) = (
        context.manifest.data.image_size,
        context.manifest.data.chunk,
        context.action_dim,
    );
    let episodes = Arc::new(context.eval_episodes.clone());
    let tokens_of = episode_tokens(&context.index, &episodes, &context.tokenizer)?;
    let read = episode_loader(
        &context.index,
        &episodes,
        crate::context::frame_size_of(&context.manifest),
        Wanted {
            labels: false,
            actions: true,
            state: context.manifest.model.proprioception,
            wrist: context.manifest.model.wrist_camera,
            future_labels: false,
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
            let knowledge = pwke.forward(
                images(&batch, false, size, &device),
                tokens(&batch, &device),
            );
            let (actions, _) = policy.forward(
                &knowledge,
                tokens(&batch, &device),
                &instruction_lengths(&batch),
                extras(&batch, context, &device),
            );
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
