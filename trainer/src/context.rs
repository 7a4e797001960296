//! What every phase shares: the run's manifest, device, shard index and training stream, the label layout,
//! how each model is built, frozen checkpoints of earlier phases, and the batch → tensor conversions.

use std::path::PathBuf;
use std::sync::Arc;

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::{DType, FloatDType};

use crate::checkpoint;
use crate::data::{
    read_episode, Batch, DatasetIndex, EpisodeEntry, EpisodeLoader, FrameResize, FrameSize,
    LabelsPresent, SampleStream, Wanted,
};
use crate::error::{Result, TrainError};
use crate::manifest::{BackboneKind, Backend, Manifest, VariationKind, WeightsDtype};
use crate::model::lwvq::Lwvq;
use crate::model::policy::{Extras, FutureMaps, Policy, PolicyShape};
use crate::model::pwke::{Backbone, EncoderSource, LabelMaps, Pwke, WorldKnowledge};
use crate::phase::PhaseKind;
use crate::tokenizer::InstructionTokenizer;
use deltavla_models::{DinoV2, Llama, LoraConfig, TimmVit};

/// What building, loading and running the models needs, and nothing about the data stream: training holds
/// one inside its [`Context`], `train serve` builds one from a run's record (`run_record.rs`), so both
/// construct the same modules the same way.
#[derive(Clone)]
pub(crate) struct ModelSpec {
    pub(crate) manifest: Manifest,
    pub(crate) device: Device,
    pub(crate) labels: LabelsPresent,
    pub(crate) action_dim: usize,
    pub(crate) state_dim: usize,
    /// The label maps the PWKE decoders reconstruct.
    pub(crate) maps: LabelMaps,
    /// The DINOv2 encoder named by `model.geometry_backbone`, loaded once.
    pub(crate) geometry_backbone: Option<DinoV2>,
    /// OpenVLA's pretrained featurizers (DINOv2, SigLIP) of `model.weights`, loaded once, with LoRA.
    pub(crate) openvla: Option<(TimmVit, TimmVit)>,
    /// OpenVLA's language model of `model.weights`, loaded once, with LoRA (the policy's transformer).
    pub(crate) openvla_lm: Option<Llama>,
    pub(crate) tokenizer: Arc<InstructionTokenizer>,
    /// Fingerprint of the pretrained weights the frozen parts are built from ([`base_weights`]).
    pub(crate) base_weights: Option<String>,
}

/// A training run: the model specification plus the shard index and the training stream. It derefs to its
/// [`ModelSpec`] so the phases read `context.manifest`, `context.device`, … wherever those live.
pub(crate) struct Context {
    pub(crate) spec: ModelSpec,
    pub(crate) index: Arc<DatasetIndex>,
    /// The training episodes (the stream's episode list) and the held-out ones.
    pub(crate) train_episodes: Arc<Vec<EpisodeEntry>>,
    pub(crate) eval_episodes: Vec<EpisodeEntry>,
    pub(crate) train: Arc<SampleStream>,
}

impl std::ops::Deref for Context {
    type Target = ModelSpec;
    fn deref(&self) -> &ModelSpec {
        &self.spec
    }
}

pub(crate) fn device_for(backend: Backend) -> Device {
    match backend {
        Backend::Cpu => Device::flex(),
        Backend::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
    }
}

/// The frozen DINOv2 encoder of `model.geometry_backbone` (a Depth-Anything V2 checkpoint), when set.
/// The frozen geometry encoder and the SHA-256 of the file it came from.
pub(crate) struct GeometryBackbone {
    pub(crate) encoder: DinoV2,
    pub(crate) sha256: String,
}

pub(crate) fn load_geometry_backbone(
    manifest: &Manifest,
    device: &Device,
) -> Result<Option<GeometryBackbone>> {
    let Some(path) = &manifest.model.geometry_backbone else {
        return Ok(None);
    };
    let located = deltavla_models::load_depth_anything(path, device)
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
    Ok(Some(GeometryBackbone {
        encoder: located.model.encoder().clone(),
        sha256: located.sha256,
    }))
}

/// Fingerprint of the pretrained weights a model is built on: OpenVLA's `model.weights` directory (its
/// index and shard headers, and sampled blocks of every shard's bytes) and the `model.geometry_backbone`
/// file (its SHA-256, computed as it loads); None when the manifest names neither. Checkpoints record it, as they hold only
/// the trainable tensors.
pub(crate) fn base_weights(
    manifest: &Manifest,
    geometry: Option<&GeometryBackbone>,
) -> Result<Option<String>> {
    const SAMPLES: u64 = 64;
    let mut hasher = deltavla_core::hashing::KeyHasher::new("deltavla.base-weights.v1");
    let mut any = false;
    if let (BackboneKind::Openvla, Some(dir)) = (manifest.model.backbone, &manifest.model.weights) {
        let checkpoint = deltavla_models::HfCheckpoint::open(dir)
            .map_err(|e| TrainError::shards(dir, e.to_string()))?;
        hasher.str("openvla").str(checkpoint.fingerprint());
        for file in checkpoint.files() {
            let sampled = deltavla_core::hashing::sampled_sha256_hex(&file, SAMPLES)
                .map_err(|e| TrainError::io(&file, e))?;
            hasher.str(&sampled);
        }
        any = true;
    }
    if let Some(geometry) = geometry {
        hasher.str("geometry").str(&geometry.sha256);
        any = true;
    }
    Ok(any.then(|| hasher.finish()))
}

/// The manifest's LoRA rank and α, A seeded from the run's seed mixed with `salt` (one stream per model part).
fn lora_config(manifest: &Manifest, salt: u64) -> LoraConfig {
    LoraConfig {
        rank: manifest.model.lora_rank,
        alpha: manifest.model.lora_alpha,
        seed: manifest.train.seed ^ salt,
    }
}

/// The dtype the frozen OpenVLA weights are stored in on `device` (`model.weights_dtype`; `auto` is f16 on
/// a wgpu device with f16 support, else f32). `f16` on a device without it is refused.
fn frozen_dtype(manifest: &Manifest, device: &Device) -> Result<FloatDType> {
    let has_f16 = device.supports_dtype(DType::F16);
    match manifest.model.weights_dtype {
        WeightsDtype::F32 => Ok(FloatDType::F32),
        WeightsDtype::F16 if has_f16 => Ok(FloatDType::F16),
        WeightsDtype::F16 => Err(TrainError::shards(
            manifest.model.weights.as_deref().unwrap_or(std::path::Path::new("")),
            format!("model.weights_dtype = \"f16\", but {device:?} has no f16 support; use \"f32\" or \"auto\""),
        )),
        WeightsDtype::Auto if has_f16 && manifest.train.backend == Backend::Wgpu => {
            Ok(FloatDType::F16)
        }
        WeightsDtype::Auto => Ok(FloatDType::F32),
    }
}

/// OpenVLA's featurizers of `model.weights` when `model.backbone = "openvla"`, LoRA attached (seeded by
/// the run's seed) and every pretrained tensor frozen; the image size is checked against the checkpoint's.
pub(crate) fn load_openvla(
    manifest: &Manifest,
    device: &Device,
) -> Result<Option<(TimmVit, TimmVit)>> {
    let (BackboneKind::Openvla, Some(dir)) = (manifest.model.backbone, &manifest.model.weights)
    else {
        return Ok(None);
    };
    let (dino, siglip, cfg, random) = deltavla_models::load_openvla_featurizers(dir, device)
        .map_err(|e| TrainError::shards(dir, e.to_string()))?;
    let size = manifest.data.image_size;
    if cfg.featurizer.img_size != size || cfg.fused_featurizer.img_size != size {
        return Err(TrainError::shards(
            dir,
            format!(
                "the checkpoint's featurizers take {}-px pictures; set data.image_size = {} (it is {size})",
                cfg.featurizer.img_size, cfg.featurizer.img_size
            ),
        ));
    }
    tracing::info!(
        "PWKE encoders on OpenVLA's pretrained featurizers of {} (DINOv2 {} blocks × {}, SigLIP {} blocks × {}; LoRA r = {}, α = {})",
        dir.display(),
        cfg.featurizer.feature_block() + 1,
        cfg.featurizer.dim,
        cfg.fused_featurizer.feature_block() + 1,
        cfg.fused_featurizer.dim,
        manifest.model.lora_rank,
        manifest.model.lora_alpha
    );
    if random {
        tracing::warn!("the OpenVLA featurizers have RANDOM TEST WEIGHTS");
    }
    let lora = lora_config(manifest, 0);
    let dtype = frozen_dtype(manifest, device)?;
    tracing::info!("the featurizers' frozen weights are stored as {dtype:?}");
    Ok(Some((
        dino.attach_lora(&lora).store_frozen_as(dtype),
        siglip.attach_lora(&lora).store_frozen_as(dtype),
    )))
}

/// The instruction tokenizer's file: `model.tokenizer`, or with `model.backbone = "openvla"` and no
/// `model.tokenizer`, the weights directory's own `tokenizer.json` (the policy embeds instructions with the
/// LM's embedding, so its ids must be the LM's); `None`: the shipped one.
pub(crate) fn instruction_tokenizer(manifest: &Manifest) -> Result<Option<PathBuf>> {
    match (
        &manifest.model.tokenizer,
        manifest.model.backbone,
        &manifest.model.weights,
    ) {
        (Some(path), _, _) => Ok(Some(path.clone())),
        (None, BackboneKind::Openvla, Some(dir)) => {
            let file = dir.join("tokenizer.json");
            if file.is_file() {
                Ok(Some(file))
            } else {
                Err(TrainError::shards(
                    dir,
                    "has no tokenizer.json; with model.backbone = \"openvla\" the instructions are read with the checkpoint's tokenizer (or set model.tokenizer)",
                ))
            }
        }
        _ => Ok(None),
    }
}

/// With `model.backbone = "openvla"` instructions are read as OpenVLA reads them: inside its prompt,
/// BOS first (`deltavla_models::openvla_prompt`); otherwise as they are.
pub(crate) fn with_prompt(
    manifest: &Manifest,
    tokenizer: InstructionTokenizer,
) -> InstructionTokenizer {
    match manifest.model.backbone {
        BackboneKind::Openvla => tokenizer.with_openvla_prompt(),
        BackboneKind::Scratch => tokenizer,
    }
}

/// OpenVLA's language model of `model.weights` when `model.backbone = "openvla"`, LoRA attached and every
/// pretrained tensor frozen.
pub(crate) fn load_openvla_lm(manifest: &Manifest, device: &Device) -> Result<Option<Llama>> {
    let (BackboneKind::Openvla, Some(dir)) = (manifest.model.backbone, &manifest.model.weights)
    else {
        return Ok(None);
    };
    let (lm, cfg) = deltavla_models::load_openvla_language_model(dir, device)
        .map_err(|e| TrainError::shards(dir, e.to_string()))?;
    tracing::info!(
        "policy on OpenVLA's language model ({} layers × {}, {} heads) under CV-Atten",
        cfg.layers,
        cfg.hidden_size,
        cfg.heads
    );
    let dtype = frozen_dtype(manifest, device)?;
    tracing::info!("the language model's frozen weights are stored as {dtype:?}");
    Ok(Some(
        lm.attach_lora(&lora_config(manifest, 0x11_4d))
            .store_frozen_as(dtype),
    ))
}

pub(crate) fn images(batch: &Batch, later: bool, size: usize, device: &Device) -> Tensor<4> {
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

/// The policy's optional inputs of a batch (state, wrist frames), those the manifest switches on.
pub(crate) fn extras(batch: &Batch, context: &ModelSpec, device: &Device) -> Extras {
    let model = &context.manifest.model;
    let size = context.manifest.data.image_size;
    let width = batch.state.len() / batch.size.max(1);
    Extras {
        state: (model.proprioception && width > 0).then(|| {
            Tensor::from_data(
                TensorData::new(batch.state.clone(), [batch.size, width]),
                device,
            )
        }),
        wrist: (model.wrist_camera && !batch.wrist_t.is_empty()).then(|| {
            Tensor::from_data(
                TensorData::new(batch.wrist_t.clone(), [batch.size, 3, size, size]),
                device,
            )
        }),
    }
}

/// The batch's instruction embedding rows `[B, instruction_tokens]` (0 = padding).
pub(crate) fn tokens(batch: &Batch, device: &Device) -> Tensor<2, Int> {
    let values: Vec<i64> = batch.tokens.iter().map(|&t| i64::from(t)).collect();
    let width = batch.tokens.len() / batch.size.max(1);
    Tensor::from_data(TensorData::new(values, [batch.size, width]), device)
}

/// Each sample's number of real instruction tokens.
pub(crate) fn instruction_lengths(batch: &Batch) -> Vec<usize> {
    let width = batch.tokens.len() / batch.size.max(1);
    batch
        .tokens
        .chunks(width.max(1))
        .map(crate::tokenizer::real_tokens)
        .collect()
}

/// The padded instruction tokens of each episode, in order; an instruction the tokenizer cannot take
/// whole is an error naming its episode and shard file.
pub(crate) fn episode_tokens(
    index: &DatasetIndex,
    episodes: &[EpisodeEntry],
    tokenizer: &InstructionTokenizer,
) -> Result<Vec<Vec<u32>>> {
    episodes
        .iter()
        .map(|e| {
            tokenizer.encode_padded(&e.instruction).map_err(|reason| {
                TrainError::shards(
                    &index.files[e.file],
                    format!("episode {} ({}): {reason}", e.index, e.key),
                )
            })
        })
        .collect()
}

/// The frames' size and resize of a manifest: `data.image_size`², with OpenVLA's processor resize
/// (Pillow's BICUBIC) under `model.backbone = "openvla"`, else the loader's bilinear one. Training, the
/// held-out evaluation and `train serve` all resize through this.
pub(crate) fn frame_size_of(manifest: &Manifest) -> FrameSize {
    FrameSize {
        size: manifest.data.image_size,
        resize: match manifest.model.backbone {
            BackboneKind::Openvla => FrameResize::PillowBicubic,
            BackboneKind::Scratch => FrameResize::Bilinear,
        },
    }
}

/// Reads episode `i` of `episodes` (the columns `wanted`, frames as `frame` says).
pub(crate) fn episode_loader(
    index: &Arc<DatasetIndex>,
    episodes: &Arc<Vec<EpisodeEntry>>,
    frame: FrameSize,
    wanted: Wanted,
) -> EpisodeLoader {
    let (index, episodes) = (Arc::clone(index), Arc::clone(episodes));
    Arc::new(move |i| read_episode(&index, &episodes[i], frame, wanted))
}

impl Context {
    /// Reads training episode `i` (the columns `wanted`, frames at the manifest's size).
    pub(crate) fn train_loader(&self, wanted: Wanted) -> EpisodeLoader {
        episode_loader(
            &self.index,
            &self.train_episodes,
            frame_size_of(&self.manifest),
            wanted,
        )
    }
}

impl ModelSpec {
    /// The same specification on the device without autodiff (serving a model while it trains).
    pub(crate) fn for_inference(&self) -> ModelSpec {
        ModelSpec {
            device: self.device.clone().without_autodiff(),
            ..self.clone()
        }
    }

    pub(crate) fn steps(&self, stage: PhaseKind) -> usize {
        let t = &self.manifest.train;
        match stage {
            PhaseKind::Pwke => t.pwke_steps,
            PhaseKind::Lwvq => t.lwvq_steps,
            PhaseKind::Policy => t.policy_steps,
        }
    }

    pub(crate) fn peak_lr(&self, stage: PhaseKind) -> f64 {
        match stage {
            PhaseKind::Lwvq => self.manifest.optimizer.lwvq_lr,
            _ => self.manifest.optimizer.lr,
        }
    }

    pub(crate) fn new_pwke(&self) -> Pwke {
        let m = &self.manifest;
        Pwke::new(
            &m.model,
            &m.ablation,
            m.data.image_size,
            self.tokenizer.embedding_rows(),
            self.maps,
            match self.openvla.clone() {
                Some((dino, siglip)) => EncoderSource::Openvla { dino, siglip },
                None => EncoderSource::Scratch {
                    geometry_backbone: self
                        .geometry_backbone
                        .as_ref()
                        .map(|encoder| Backbone::new(encoder.clone(), m.model.dim, &self.device)),
                },
            },
            &self.device,
        )
    }

    pub(crate) fn new_lwvq(&self) -> Lwvq {
        Lwvq::new(&self.manifest.model, &self.manifest.ablation, &self.device)
    }

    pub(crate) fn new_policy(&self) -> Policy {
        let m = &self.manifest;
        let (maps, labels) = (self.maps, &self.labels);
        let future = (m.ablation.variation == VariationKind::Future).then(|| FutureMaps {
            motion: (labels.motion && maps.motion_cells > 0).then_some(maps.motion_cells),
            depth: labels.depth.then_some(maps.depth_cells),
            semantics: labels
                .semantics
                .then_some((maps.semantic_cells, maps.semantic_channels)),
        });
        Policy::new(
            &m.model,
            &m.ablation,
            PolicyShape {
                chunk: m.data.chunk,
                action_dim: self.action_dim,
                state_dim: self.state_dim,
                image_size: m.data.image_size,
                vocab_rows: self.tokenizer.embedding_rows(),
                future,
            },
            self.openvla_lm.clone(),
            &self.device,
        )
    }

    pub(crate) fn checkpoints(&self) -> PathBuf {
        self.manifest.output.checkpoint_dir.clone()
    }

    /// Loads the finished checkpoint of an earlier stage (frozen), or fails naming what is missing.
    pub(crate) fn frozen<M: Module>(&self, stage: PhaseKind, fresh: M) -> Result<M> {
        match checkpoint::latest(&self.checkpoints(), stage.name())? {
            Some((dir, state)) if state.finished => {
                self.same_inputs(&dir, &state)?;
                crate::trainable_record::load(fresh, &dir.join("model.bpk")).map(|m| m.valid())
            }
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

    /// A checkpoint trained with another tokenizer maps token ids to other embedding rows, and one trained
    /// over other pretrained weights holds adapters for a base it does not have: both refused.
    pub(crate) fn same_inputs(
        &self,
        dir: &std::path::Path,
        state: &checkpoint::CheckpointState,
    ) -> Result<()> {
        if let Some(written) = &state.base_weights {
            if self.base_weights.as_ref() != Some(written) {
                return Err(TrainError::shards(
                    dir,
                    format!(
                        "the checkpoint holds only trainable tensors, trained over other pretrained weights (fingerprint {}…) than the manifest's model.weights / model.geometry_backbone ({}); point them at the weights it was trained on",
                        &written[..written.len().min(12)],
                        self.base_weights
                            .as_deref()
                            .map_or("none".to_string(), |f| format!("fingerprint {}…", &f[..f.len().min(12)]))
                    ),
                ));
            }
        }
        match &state.tokenizer_sha256 {
            Some(written) if written != self.tokenizer.sha256() => Err(TrainError::shards(
                dir,
                format!(
                    "the checkpoint was trained with another tokenizer (sha256 {}…), the manifest's is {} (sha256 {}…); use the same model.tokenizer",
                    &written[..written.len().min(12)],
                    self.tokenizer.name(),
                    &self.tokenizer.sha256()[..12]
                ),
            )),
            _ => Ok(()),
        }
    }
}

/// The frozen PWKE's world knowledge at t and t+n (no gradient), with the cue ablations applied.
pub(crate) fn frozen_knowledge(
    pwke: &Pwke,
    batch: &Batch,
    context: &Context,
) -> (WorldKnowledge, WorldKnowledge) {
    let size = context.manifest.data.image_size;
    let plain = context.device.clone().without_autodiff();
    let words = tokens(batch, &plain);
    let now = pwke.forward(images(batch, false, size, &plain), words.clone());
    let later = pwke.forward(images(batch, true, size, &plain), words);
    (now, later)
}

/// Frozen-stage outputs re-enter the autodiff device as constants.
pub(crate) fn detached(knowledge: &WorldKnowledge, device: &Device) -> WorldKnowledge {
    let lift = |t: &Tensor<3>| Tensor::<3>::from_data(t.to_data(), device);
    WorldKnowledge {
        region: lift(&knowledge.region),
        semantic: lift(&knowledge.semantic),
        depth: lift(&knowledge.depth),
    }
}
