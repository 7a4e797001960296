//! [`Policy`]: a trained run's PWKE and policy, loaded from its checkpoints, answering one observation with
//! an action chunk. The frames go through the functions the shards and the training loader used: turned
//! upright by `deltavla_core::orientation::rotate_180` (what `prep` applies to raw LIBERO HDF5 frames),
//! resized as the loader resizes them (`context::frame_size_of`: bilinear, or OpenVLA's Pillow bicubic), scaled to [0, 1] by the batch assembler's `scale_frame`, and
//! turned into tensors by the same `images` / `tokens` / `extras` conversions training and `evaluate` use.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::checkpoint;
use crate::context::{
    base_weights, device_for, extras, images, instruction_lengths, load_geometry_backbone,
    load_openvla, load_openvla_lm, tokens, ModelSpec,
};
use crate::data::stream::scale_frame;
use crate::data::Batch;
use crate::error::{Result, TrainError};
use crate::host::host_f32;
use crate::manifest::Backend;
use crate::model::policy::Policy as PolicyNetwork;
use crate::model::pwke::Pwke;
use crate::phase::PhaseKind;
use crate::run_record::RunRecord;
use crate::tokenizer::InstructionTokenizer;

/// Largest frame side a request may carry (a 4K camera is 3840 wide); larger is a bad request, not an
/// allocation.
pub const MAX_FRAME_SIDE: usize = 4096;

/// How incoming frames are oriented.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameOrientation {
    /// As the LIBERO simulator renders them: upside down, like the raw LIBERO HDF5 files. They are turned
    /// 180° exactly as `prep` turns those files' frames.
    LiberoSim,
    /// Already upright, as the shards store frames (openpi's LIBERO example turns them client-side).
    Upright,
}

/// Which policy checkpoint of the run to serve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointChoice {
    /// The newest one written (`policy/latest.json`).
    Latest,
    /// The one with the best closed-loop success rate (`policy/best`, kept by `eval.closed_loop_every`).
    Best,
    /// The step directory `policy/step-NNNNNNNN`.
    Step(usize),
}

impl std::str::FromStr for CheckpointChoice {
    type Err = String;
    fn from_str(text: &str) -> std::result::Result<Self, String> {
        match text {
            "latest" => Ok(CheckpointChoice::Latest),
            "best" => Ok(CheckpointChoice::Best),
            step => step.parse().map(CheckpointChoice::Step).map_err(|_| {
                format!("--checkpoint takes a step number, `latest` or `best`, not `{step}`")
            }),
        }
    }
}

/// One RGB frame, interleaved `height × width × 3` u8 (numpy's `H×W×3` layout).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub height: usize,
    pub width: usize,
    pub rgb: Vec<u8>,
}

/// What the policy sees at one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub image: Frame,
    /// Needed when the model reads the wrist camera.
    pub wrist_image: Option<Frame>,
    /// Needed when the model reads the proprioceptive state (`state_dim` values, as the shards').
    pub state: Option<Vec<f32>>,
    pub prompt: String,
}

/// `chunk × action_dim` actions, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    pub chunk: usize,
    pub action_dim: usize,
    pub values: Vec<f32>,
}

/// A trained run, ready to act.
pub struct Policy {
    spec: ModelSpec,
    pwke: Pwke,
    network: PolicyNetwork,
    record: RunRecord,
    frames: FrameOrientation,
    checkpoint_dir: PathBuf,
    checkpoint_step: usize,
}

fn bad(reason: impl Into<String>) -> TrainError {
    TrainError::Request(reason.into())
}

impl Policy {
    /// Loads the run at `run` (its log directory, or a directory holding it): the finished PWKE and the
    /// chosen policy checkpoint, on `backend` (default: the manifest's `train.backend`).
    pub fn load(
        run: &Path,
        choice: CheckpointChoice,
        frames: FrameOrientation,
        backend: Option<Backend>,
    ) -> Result<Policy> {
        let (log_dir, record) = RunRecord::locate(run)?;
        let manifest = record.manifest.clone();
        let kept = log_dir.join("tokenizer.json");
        let tokenizer = crate::context::with_prompt(
            &manifest,
            InstructionTokenizer::load(Some(&kept), manifest.model.instruction_tokens)?,
        );
        if tokenizer.sha256() != record.tokenizer_sha256 {
            return Err(TrainError::shards(
                &kept,
                "this tokenizer is not the one the run was trained with (its SHA-256 differs from run.json's)",
            ));
        }
        let device = device_for(backend.unwrap_or(manifest.train.backend));
        let geometry = load_geometry_backbone(&manifest, &device)?;
        let spec = ModelSpec {
            base_weights: base_weights(&manifest, geometry.as_ref())?,
            geometry_backbone: geometry.map(|g| g.encoder),
            openvla: load_openvla(&manifest, &device)?,
            openvla_lm: load_openvla_lm(&manifest, &device)?,
            device,
            labels: record.labels.clone(),
            action_dim: record.action_dim,
            state_dim: record.state_dim,
            maps: record.maps,
            manifest,
            tokenizer: Arc::new(tokenizer),
        };
        let pwke = spec.frozen(PhaseKind::Pwke, spec.new_pwke())?;
        let (checkpoint_dir, state) = policy_checkpoint(&spec.checkpoints(), choice)?;
        spec.same_inputs(&checkpoint_dir, &state)?;
        let network =
            crate::trainable_record::load(spec.new_policy(), &checkpoint_dir.join("model.bpk"))?;
        Ok(Policy {
            spec,
            pwke,
            network,
            record,
            frames,
            checkpoint_dir,
            checkpoint_step: state.step,
        })
    }

    /// A policy over models already in memory (the trainer's closed-loop evaluation of a step).
    pub(crate) fn from_parts(
        spec: ModelSpec,
        pwke: Pwke,
        network: PolicyNetwork,
        record: RunRecord,
        checkpoint_dir: PathBuf,
        checkpoint_step: usize,
    ) -> Policy {
        Policy {
            spec,
            pwke,
            network,
            record,
            frames: FrameOrientation::LiberoSim,
            checkpoint_dir,
            checkpoint_step,
        }
    }

    pub fn record(&self) -> &RunRecord {
        &self.record
    }

    pub fn frames(&self) -> FrameOrientation {
        self.frames
    }

    pub fn checkpoint(&self) -> (&Path, usize) {
        (&self.checkpoint_dir, self.checkpoint_step)
    }

    pub fn chunk(&self) -> usize {
        self.spec.manifest.data.chunk
    }

    /// One frame as the model takes it: upright, resized to `data.image_size`², planar RGB u8.
    pub fn model_frame(&self, frame: &Frame, what: &str) -> Result<Vec<u8>> {
        let (h, w) = (frame.height, frame.width);
        if h == 0 || w == 0 || h > MAX_FRAME_SIDE || w > MAX_FRAME_SIDE {
            return Err(bad(format!(
                "{what}: a {h}×{w} frame (each side 1..={MAX_FRAME_SIDE})"
            )));
        }
        if frame.rgb.len() != h * w * 3 {
            return Err(bad(format!(
                "{what}: {} bytes for a {h}×{w}×3 frame",
                frame.rgb.len()
            )));
        }
        let mut pixels = frame.rgb.clone();
        if self.frames == FrameOrientation::LiberoSim {
            deltavla_core::orientation::rotate_180(&mut pixels, h, w);
        }
        let mut planar = Vec::new();
        crate::context::frame_size_of(&self.spec.manifest)
            .resize(&pixels, h, w, &mut planar)
            .map_err(|e| bad(format!("{what}: {e}")))?;
        Ok(planar)
    }

    /// The action chunk for one observation. A request the model cannot take is
    /// [`TrainError::Request`]; anything else is the server's own failure.
    pub fn act(&self, observation: &Observation) -> Result<ActionChunk> {
        let model = &self.spec.manifest.model;
        let size = self.spec.manifest.data.image_size;
        if observation.prompt.trim().is_empty() {
            return Err(bad("prompt: empty"));
        }
        let tokens_row = self
            .spec
            .tokenizer
            .encode_padded(&observation.prompt)
            .map_err(|reason| bad(format!("prompt: {reason}")))?;
        let mut batch = Batch {
            size: 1,
            tokens: tokens_row,
            ..Batch::default()
        };
        scale_frame(
            &self.model_frame(&observation.image, "observation/image")?,
            &mut batch.images_t,
        );
        if model.wrist_camera {
            let wrist = observation.wrist_image.as_ref().ok_or_else(|| {
                bad("observation/wrist_image: missing (this policy reads the wrist camera)")
            })?;
            scale_frame(
                &self.model_frame(wrist, "observation/wrist_image")?,
                &mut batch.wrist_t,
            );
        }
        if model.proprioception && self.spec.state_dim > 0 {
            let state = observation.state.as_ref().ok_or_else(|| {
                bad("observation/state: missing (this policy reads the proprioceptive state)")
            })?;
            if state.len() != self.spec.state_dim {
                return Err(bad(format!(
                    "observation/state: {} values, the run's state has {}",
                    state.len(),
                    self.spec.state_dim
                )));
            }
            if let Some(i) = state.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!("observation/state: value {i} is {}", state[i])));
            }
            batch.state.clone_from(state);
        }
        let device = &self.spec.device;
        let knowledge = self
            .pwke
            .forward(images(&batch, false, size, device), tokens(&batch, device));
        let (actions, _) = self.network.forward(
            &knowledge,
            tokens(&batch, device),
            &instruction_lengths(&batch),
            extras(&batch, &self.spec, device),
        );
        let values = host_f32(actions, "the served actions")?;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(TrainError::Device(
                "the policy produced a non-finite action".into(),
            ));
        }
        Ok(ActionChunk {
            chunk: self.chunk(),
            action_dim: self.spec.action_dim,
            values,
        })
    }
}

/// The policy checkpoint directory `choice` names, with its state.
fn policy_checkpoint(
    root: &Path,
    choice: CheckpointChoice,
) -> Result<(PathBuf, checkpoint::CheckpointState)> {
    let stage = PhaseKind::Policy.name();
    let read = |dir: PathBuf| -> Result<(PathBuf, checkpoint::CheckpointState)> {
        let path = dir.join("state.json");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            let available = checkpoint::available(root, stage);
            TrainError::shards(
                &dir,
                format!("no policy checkpoint here ({e}); this run has: {available}"),
            )
        })?;
        let state = serde_json::from_str(&text)
            .map_err(|e| TrainError::shards(&path, format!("corrupt checkpoint state: {e}")))?;
        Ok((dir, state))
    };
    match choice {
        CheckpointChoice::Latest => checkpoint::latest(root, stage)?.ok_or_else(|| {
            TrainError::shards(
                checkpoint::stage_dir(root, stage),
                "no policy checkpoint: train the policy stage first",
            )
        }),
        CheckpointChoice::Best => read(checkpoint::best_dir(root, stage)),
        CheckpointChoice::Step(step) => read(checkpoint::step_dir(root, stage, step)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoint_choices_parse_and_a_bad_one_says_what_is_taken() {
        assert_eq!("latest".parse(), Ok(CheckpointChoice::Latest));
        assert_eq!("best".parse(), Ok(CheckpointChoice::Best));
        assert_eq!("40".parse(), Ok(CheckpointChoice::Step(40)));
        let bad = "newest".parse::<CheckpointChoice>().unwrap_err();
        assert!(bad.contains("a step number, `latest` or `best`"), "{bad}");
    }
}
