//! OpenVLA (`OpenVLAForActionPrediction`, Prismatic `dinosiglip-vit-so-224px` + `fused-gelu-mlp` +
//! `llama2-7b-pure`) loaded from the Hugging Face checkpoint under its own key names, computed as
//! `modeling_prismatic.py` computes it:
//! - `pixel_values` `[B, 6, H, W]` is split into the DINOv2 input (channels 0–2) and the SigLIP input
//!   (3–5); each featurizer gives the patch tokens of its second-to-last block (`timm_vit.rs`); the two are
//!   concatenated per patch: `[B, N, 1024 + 1152]`;
//! - the projector is `fc1 → GELU → fc2 → GELU → fc3` (`4·vision_dim` wide after fc1);
//! - the language model's input is `embed(ids[:, :1])`, the projected patches, `embed(ids[:, 1:])` — the
//!   patches go right after BOS — and the LM is causal over the whole sequence (`llama.rs`).
//!
//! LoRA (`lora.rs`) can be attached to every linear layer that is computed except the LM's output layer
//! (PEFT's `all-linear`); everything else is then frozen.

use burn::prelude::*;
use deltavla_kernels::activation::gelu;
use serde_json::Value;

use deltavla_kernels::preprocess::OpenvlaPreprocess;
use deltavla_kernels::{Engine, FrameBatch};

use crate::llama::{Llama, LlamaConfig};
use crate::lora::{AdaptedLinear, LoraConfig};
use crate::timm_vit::{TimmVit, TimmVitConfig, DINOV2_REG4_ID, SIGLIP_SO400M_ID};
use crate::weights::{key, TensorStore, WeightError, WeightSource};

/// Both featurizers and the language model.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenVlaConfig {
    pub featurizer: TimmVitConfig,
    pub fused_featurizer: TimmVitConfig,
    pub llm: LlamaConfig,
}

/// The official checkpoint's config file.
pub const OFFICIAL_CONFIG: &str = "config.json";
/// A reduced test model's description (see [`OpenVlaConfig::from_dir`]).
pub const REDUCED_CONFIG: &str = "deltavla-openvla.json";

/// An input the model cannot take (wrong picture size, token id outside the vocabulary, …).
#[derive(Debug, thiserror::Error)]
#[error("OpenVLA input: {0}")]
pub struct OpenVlaInputError(pub String);

impl OpenVlaConfig {
    /// `openvla/openvla-7b`: both ViTs at 224 px, Llama-2-7B with 32,064 vocabulary rows.
    pub fn openvla_7b() -> OpenVlaConfig {
        let vit = |id| TimmVitConfig::for_timm_id(id, 224);
        match (vit(DINOV2_REG4_ID), vit(SIGLIP_SO400M_ID)) {
            (Some(featurizer), Some(fused_featurizer)) => OpenVlaConfig {
                featurizer,
                fused_featurizer,
                llm: LlamaConfig::llama2_7b(32064),
            },
            // Both ids are the ones `for_timm_id` knows.
            _ => unreachable!("OpenVLA's timm ids are known"),
        }
    }

    /// Reads an OpenVLA `config.json` (`PrismaticConfig`): `timm_model_ids`, `image_sizes`,
    /// `use_fused_vision_backbone`, `arch_specifier`, `text_config`.
    pub fn from_hf_config(json: &Value) -> Result<OpenVlaConfig, String> {
        if json["use_fused_vision_backbone"].as_bool() != Some(true) {
            return Err(
                "only fused (DINOv2 + SigLIP) vision backbones are supported \
                        (use_fused_vision_backbone is not true)"
                    .into(),
            );
        }
        if let Some(arch) = json["arch_specifier"].as_str() {
            if !arch.ends_with("fused-gelu-mlp") {
                return Err(format!(
                    "arch_specifier '{arch}': only fused-gelu-mlp is supported"
                ));
            }
        }
        let ids: Vec<&str> = json["timm_model_ids"]
            .as_array()
            .ok_or("no timm_model_ids")?
            .iter()
            .filter_map(Value::as_str)
            .collect();
        let sizes: Vec<usize> = json["image_sizes"]
            .as_array()
            .ok_or("no image_sizes")?
            .iter()
            .filter_map(Value::as_u64)
            .map(|s| s as usize)
            .collect();
        if ids.len() != 2 || sizes.len() != 2 {
            return Err("timm_model_ids and image_sizes must have two entries each".into());
        }
        if let Some(acts) = json["timm_override_act_layers"].as_array() {
            if acts.iter().any(|a| !a.is_null()) {
                return Err("timm_override_act_layers other than null are not supported".into());
            }
        }
        let vit = |i: usize| {
            TimmVitConfig::for_timm_id(ids[i], sizes[i])
                .ok_or_else(|| format!("timm id '{}' is not supported", ids[i]))
        };
        Ok(OpenVlaConfig {
            featurizer: vit(0)?,
            fused_featurizer: vit(1)?,
            llm: LlamaConfig::from_hf(&json["text_config"])?,
        })
    }

    /// The config of a weights directory: the official `config.json` when there is one, else a reduced test
    /// model's `deltavla-openvla.json` (each featurizer's `timm_id`, `dim`, `depth`, `heads`, `img_size`,
    /// the `text_config`, and `random_test_weights`). Returns the config and whether the weights are random
    /// test weights (the caller warns).
    pub fn from_dir(dir: &std::path::Path) -> Result<(OpenVlaConfig, bool), WeightError> {
        let read = |name: &str| -> Result<Option<Value>, WeightError> {
            let path = dir.join(name);
            if !path.is_file() {
                return Ok(None);
            }
            let text = std::fs::read(&path).map_err(|e| WeightError::Read {
                path: path.clone(),
                reason: e.to_string(),
            })?;
            serde_json::from_slice(&text)
                .map(Some)
                .map_err(|e| WeightError::Read {
                    path,
                    reason: format!("not JSON: {e}"),
                })
        };
        let unsupported = |name: &str, reason: String| WeightError::Unsupported {
            path: dir.join(name),
            reason,
        };
        if let Some(json) = read(OFFICIAL_CONFIG)? {
            let cfg = OpenVlaConfig::from_hf_config(&json)
                .map_err(|reason| unsupported(OFFICIAL_CONFIG, reason))?;
            return Ok((cfg, false));
        }
        let Some(json) = read(REDUCED_CONFIG)? else {
            return Err(WeightError::Read {
                path: dir.to_path_buf(),
                reason: format!(
                    "neither {OFFICIAL_CONFIG} nor {REDUCED_CONFIG} is in this directory"
                ),
            });
        };
        let vit = |section: &str| -> Result<TimmVitConfig, String> {
            let s = &json[section];
            let get = |k: &str| {
                s[k].as_u64()
                    .map(|v| v as usize)
                    .ok_or_else(|| format!("{section}.{k} is not a non-negative integer"))
            };
            let id = s["timm_id"]
                .as_str()
                .ok_or_else(|| format!("{section}.timm_id is missing"))?;
            Ok(TimmVitConfig::for_timm_id(id, get("img_size")?)
                .ok_or_else(|| format!("timm id '{id}' is not supported"))?
                .with_size(get("dim")?, get("depth")?, get("heads")?))
        };
        let cfg = (|| -> Result<OpenVlaConfig, String> {
            Ok(OpenVlaConfig {
                featurizer: vit("featurizer")?,
                fused_featurizer: vit("fused_featurizer")?,
                llm: LlamaConfig::from_hf(&json["text_config"])?,
            })
        })()
        .map_err(|reason| unsupported(REDUCED_CONFIG, reason))?;
        Ok((cfg, json["random_test_weights"].as_bool() == Some(true)))
    }

    pub fn vision_dim(&self) -> usize {
        self.featurizer.dim + self.fused_featurizer.dim
    }

    /// Patches per picture (the projected tokens inserted after BOS).
    pub fn patches(&self) -> usize {
        self.featurizer.grid() * self.featurizer.grid()
    }

    fn check(&self) -> Result<(), String> {
        let (a, b) = (&self.featurizer, &self.fused_featurizer);
        if a.grid() != b.grid() {
            return Err(format!(
                "the featurizers' patch grids differ ({} vs {})",
                a.grid(),
                b.grid()
            ));
        }
        if a.depth < 2 || b.depth < 2 {
            return Err("each featurizer needs at least two blocks".into());
        }
        Ok(())
    }
}

/// OpenVLA's two pretrained featurizers (DINOv2, SigLIP) from a weights directory (official config and
/// shards, or a reduced test model), strictly for the `vision_backbone.*` keys (the rest of the checkpoint
/// is not read), with the directory's config.
pub fn load_openvla_featurizers(
    dir: &std::path::Path,
    device: &Device,
) -> Result<(TimmVit, TimmVit, OpenVlaConfig, bool), WeightError> {
    let (cfg, random) = OpenVlaConfig::from_dir(dir)?;
    cfg.check().map_err(|reason| WeightError::Unsupported {
        path: dir.to_path_buf(),
        reason,
    })?;
    let store = crate::hf_checkpoint::HfCheckpoint::open(dir)?;
    let mut ws = WeightSource::new(&store, device);
    let featurizer = TimmVit::load(&mut ws, "vision_backbone.featurizer", &cfg.featurizer);
    let fused = TimmVit::load(
        &mut ws,
        "vision_backbone.fused_featurizer",
        &cfg.fused_featurizer,
    );
    ws.finish(|k| !k.starts_with("vision_backbone."))?;
    Ok((featurizer, fused, cfg, random))
}

/// OpenVLA's language model (Llama-2) from a weights directory, strictly for the `language_model.*` keys,
/// with its config.
pub fn load_openvla_language_model(
    dir: &std::path::Path,
    device: &Device,
) -> Result<(Llama, LlamaConfig), WeightError> {
    let (cfg, _) = OpenVlaConfig::from_dir(dir)?;
    let store = crate::hf_checkpoint::HfCheckpoint::open(dir)?;
    let mut ws = WeightSource::new(&store, device);
    let lm = Llama::load(&mut ws, "language_model", &cfg.llm);
    ws.finish(|k| !k.starts_with("language_model."))?;
    Ok((lm, cfg.llm))
}

/// `PrismaticProjector` for a fused backbone.
#[derive(Module, Debug)]
struct Projector {
    fc1: AdaptedLinear,
    fc2: AdaptedLinear,
    fc3: AdaptedLinear,
}

impl Projector {
    fn load(ws: &mut WeightSource, prefix: &str, vision: usize, llm: usize) -> Projector {
        Projector {
            fc1: AdaptedLinear::load(ws, &key(prefix, "fc1"), vision, 4 * vision, true),
            fc2: AdaptedLinear::load(ws, &key(prefix, "fc2"), 4 * vision, llm, true),
            fc3: AdaptedLinear::load(ws, &key(prefix, "fc3"), llm, llm, true),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = gelu(self.fc1.forward(x));
        let x = gelu(self.fc2.forward(x));
        self.fc3.forward(x)
    }
}

/// Every intermediate the reference stores, for parity tests and inspection.
#[derive(Debug, Clone)]
pub struct OpenVlaTrace {
    pub dino_patches: Tensor<3>,
    pub siglip_patches: Tensor<3>,
    pub projector_out: Tensor<3>,
    pub llm_inputs_embeds: Tensor<3>,
    pub llm_last_hidden: Tensor<3>,
    pub logits: Tensor<3>,
}

#[derive(Module, Debug)]
pub struct OpenVla {
    featurizer: TimmVit,
    fused_featurizer: TimmVit,
    projector: Projector,
    language_model: Llama,
    vocab_size: usize,
}

impl OpenVla {
    pub fn load(ws: &mut WeightSource, cfg: &OpenVlaConfig) -> OpenVla {
        OpenVla {
            featurizer: TimmVit::load(ws, "vision_backbone.featurizer", &cfg.featurizer),
            fused_featurizer: TimmVit::load(
                ws,
                "vision_backbone.fused_featurizer",
                &cfg.fused_featurizer,
            ),
            projector: Projector::load(ws, "projector", cfg.vision_dim(), cfg.llm.hidden_size),
            language_model: Llama::load(ws, "language_model", &cfg.llm),
            vocab_size: cfg.llm.vocab_size,
        }
    }

    /// Loads every tensor from `store` (a [`crate::Checkpoint`] or a [`crate::HfCheckpoint`] directory) onto
    /// `device`, strictly: every missing, mis-shaped or unexpected key is reported.
    pub fn from_store(
        store: &dyn TensorStore,
        cfg: &OpenVlaConfig,
        device: &Device,
    ) -> Result<OpenVla, WeightError> {
        cfg.check().map_err(|reason| WeightError::Unsupported {
            path: store.location().to_path_buf(),
            reason,
        })?;
        let mut ws = WeightSource::new(store, device);
        let model = OpenVla::load(&mut ws, cfg);
        ws.finish(|_| false)?;
        Ok(model)
    }

    /// The (key, shape) list a config implies, without weights: what the key-tree tests compare with the
    /// official checkpoint's listing.
    pub fn expected_keys(cfg: &OpenVlaConfig, device: &Device) -> Vec<(String, Vec<usize>)> {
        let mut ws = WeightSource::probe(device);
        let _ = OpenVla::load(&mut ws, cfg);
        ws.requested().to_vec()
    }

    /// Both featurizers' patch tokens of `pixel_values` `[B, 6, H, W]`.
    pub fn vision(&self, pixel_values: Tensor<4>) -> (Tensor<3>, Tensor<3>) {
        let [b, _, h, w] = pixel_values.dims();
        let dino = pixel_values.clone().slice([0..b, 0..3, 0..h, 0..w]);
        let siglip = pixel_values.slice([0..b, 3..6, 0..h, 0..w]);
        (
            self.featurizer.patch_features(dino),
            self.fused_featurizer.patch_features(siglip),
        )
    }

    /// Checks `pixel_values`' shape and the token ids (`[B][S]`, BOS first) against the model.
    pub fn check_inputs(
        &self,
        pixel_dims: [usize; 4],
        ids: &[Vec<i64>],
    ) -> Result<(), OpenVlaInputError> {
        let [b, c, h, w] = pixel_dims;
        let size = self.featurizer.img_size();
        if c != 6 || h != size || w != size || size != self.fused_featurizer.img_size() {
            return Err(OpenVlaInputError(format!(
                "pixel_values is {pixel_dims:?}; the model takes [B, 6, {size}, {size}]"
            )));
        }
        if ids.len() != b || ids.is_empty() {
            return Err(OpenVlaInputError(format!(
                "{} id sequences for {b} pictures",
                ids.len()
            )));
        }
        let s = ids[0].len();
        for (i, row) in ids.iter().enumerate() {
            if row.len() != s || s == 0 {
                return Err(OpenVlaInputError(format!(
                    "sequence {i} has {} ids; every sequence needs the same non-zero length ({s})",
                    row.len()
                )));
            }
            if let Some(bad) = row
                .iter()
                .find(|&&t| t < 0 || t as usize >= self.vocab_size)
            {
                return Err(OpenVlaInputError(format!(
                    "sequence {i}: token id {bad} is outside the vocabulary of {}",
                    self.vocab_size
                )));
            }
        }
        Ok(())
    }

    /// The whole forward pass, keeping every intermediate.
    pub fn trace(
        &self,
        pixel_values: Tensor<4>,
        ids: &[Vec<i64>],
    ) -> Result<OpenVlaTrace, OpenVlaInputError> {
        self.check_inputs(pixel_values.dims(), ids)?;
        let device = pixel_values.device();
        let (dino_patches, siglip_patches) = self.vision(pixel_values);
        let projector_out = self.projector.forward(Tensor::cat(
            vec![dino_patches.clone(), siglip_patches.clone()],
            2,
        ));
        let (b, s) = (ids.len(), ids[0].len());
        let flat: Vec<i64> = ids.iter().flatten().copied().collect();
        let ids = Tensor::<2, Int>::from_data(TensorData::new(flat, [b, s]), &device);
        let embedded = self.language_model.embed(ids);
        let mut parts = vec![embedded.clone().slice_dim(1, 0..1), projector_out.clone()];
        if s > 1 {
            parts.push(embedded.slice_dim(1, 1..s));
        }
        let llm_inputs_embeds = Tensor::cat(parts, 1);
        let llm_last_hidden = self.language_model.hidden_states(llm_inputs_embeds.clone());
        let logits = self.language_model.logits(llm_last_hidden.clone());
        Ok(OpenVlaTrace {
            dino_patches,
            siglip_patches,
            projector_out,
            llm_inputs_embeds,
            llm_last_hidden,
            logits,
        })
    }

    /// Freezes every pretrained tensor and attaches a fresh adapter to every computed linear layer of the
    /// featurizers, the projector and the LM (not `lm_head`).
    pub fn attach_lora(self, cfg: &LoraConfig) -> OpenVla {
        let mut model = self.no_grad();
        crate::lora::attach_all(model.linears_mut(), cfg);
        model
    }

    /// Stores the frozen pretrained weights of every linear layer, the token embedding and `lm_head` as
    /// `dtype` (f16: half their memory; for openvla-7b's bf16 tensors within f16's normal range the
    /// conversion is exact). Meant after [`OpenVla::attach_lora`] or for inference.
    pub fn store_frozen_as(mut self, dtype: burn::tensor::FloatDType) -> OpenVla {
        self.featurizer = self.featurizer.store_frozen_as(dtype);
        self.fused_featurizer = self.fused_featurizer.store_frozen_as(dtype);
        for linear in [
            &mut self.projector.fc1,
            &mut self.projector.fc2,
            &mut self.projector.fc3,
        ] {
            linear.store_base_as(dtype);
        }
        self.language_model = self.language_model.store_frozen_as(dtype);
        self
    }

    /// The keys of the checkpoint's linear layers that are never computed (see [`TimmVit::unused_linears`]).
    pub fn unused_linears(&self) -> Vec<String> {
        let mut out = self.featurizer.unused_linears().to_vec();
        out.extend_from_slice(self.fused_featurizer.unused_linears());
        out
    }

    /// Loads a PEFT-layout adapter directory onto every computed linear layer (adapters of the layers that
    /// are never computed are accepted and ignored); the pretrained tensors are frozen.
    pub fn load_lora(self, dir: &std::path::Path) -> Result<(OpenVla, LoraConfig), WeightError> {
        let unused = self.unused_linears();
        let mut model = self.no_grad();
        let cfg = crate::lora_files::load_adapters(model.linears_mut(), dir, &unused)?;
        Ok((model, cfg))
    }

    /// Every linear layer that is computed and may be adapted, in checkpoint-key order of building.
    pub fn linears(&self) -> Vec<&AdaptedLinear> {
        let mut out = self.featurizer.linears();
        out.extend(self.fused_featurizer.linears());
        out.extend([
            &self.projector.fc1,
            &self.projector.fc2,
            &self.projector.fc3,
        ]);
        out.extend(self.language_model.linears());
        out
    }

    pub fn linears_mut(&mut self) -> Vec<&mut AdaptedLinear> {
        let mut out = self.featurizer.linears_mut();
        out.extend(self.fused_featurizer.linears_mut());
        out.extend([
            &mut self.projector.fc1,
            &mut self.projector.fc2,
            &mut self.projector.fc3,
        ]);
        out.extend(self.language_model.linears_mut());
        out
    }
}

/// OpenVLA's `pixel_values` `[6, size, size]` (channel-major) of an RGB picture (`HWC`, u8, any size), as
/// `PrismaticProcessor` makes them with `resize-naive`: Pillow's BICUBIC resize to `size`², `x/255`,
/// ImageNet's mean/std for channels 0–2 and 0.5/0.5 for 3–5 (`deltavla_kernels::preprocess::
/// OpenvlaPreprocess`, whose GPU launcher gives the same bytes).
pub fn openvla_pixel_values(
    rgb: &[u8],
    height: usize,
    width: usize,
    size: usize,
) -> Result<Vec<f32>, OpenVlaInputError> {
    let batch = FrameBatch::new("openvla pixel values", 1, height, width, rgb)
        .map_err(|e| OpenVlaInputError(e.to_string()))?;
    OpenvlaPreprocess::new(size)
        .run(Engine::CpuReference, &batch)
        .map(|out| out.tensor.data)
        .map_err(|e| OpenVlaInputError(e.to_string()))
}
