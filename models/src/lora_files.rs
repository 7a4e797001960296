//! LoRA adapters on disk, in PEFT's layout so other tools can read them: a directory holding
//! `adapter_model.safetensors` (f32 `base_model.model.<key>.lora_A.weight` `[r, in]` and
//! `….lora_B.weight` `[out, r]`) and `adapter_config.json` (`peft_type`, `r`, `lora_alpha`,
//! `target_modules`, `init_lora_weights`). Loading is strict: an adapter for a layer the model does not
//! have, a missing one, a wrong shape or a rank that disagrees with the config is an error naming the file.
//!
//! [`write_merged`] folds adapters into a Hugging Face checkpoint directory without loading the model:
//! each shard is copied and only the adapted weights' byte ranges are rewritten (`W + (α/r) · B A`, encoded
//! in the shard's own dtype, bf16/f16 rounded to nearest even), so the merged directory has the base's
//! index, headers, dtypes and every other tensor byte for byte.

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use burn::prelude::*;
use deltavla_core::atomic::write_atomic;
use serde_json::{json, Value};

use crate::hf_checkpoint::HfCheckpoint;
use crate::lora::{AdaptedLinear, LoraConfig};
use crate::weights::{Checkpoint, TensorStore, WeightError};

pub const ADAPTER_WEIGHTS: &str = "adapter_model.safetensors";
pub const ADAPTER_CONFIG: &str = "adapter_config.json";
/// PEFT's prefix of every adapter key (the wrapped model is `base_model.model`).
const PEFT_PREFIX: &str = "base_model.model.";

fn io_err(path: &Path, err: impl std::fmt::Display) -> WeightError {
    WeightError::Read {
        path: path.to_path_buf(),
        reason: err.to_string(),
    }
}

fn adapter_keys(layer: &str) -> (String, String) {
    (
        format!("{PEFT_PREFIX}{layer}.lora_A.weight"),
        format!("{PEFT_PREFIX}{layer}.lora_B.weight"),
    )
}

fn host_f32(t: Tensor<2>, path: &Path) -> Result<Vec<f32>, WeightError> {
    (t.to_data().try_to_vec::<f32>()).map_err(|e| {
        io_err(
            path,
            format!("cannot read a tensor back from the device: {e:?}"),
        )
    })
}

/// Writes every adapter of `linears` (all must carry one) to `dir`, atomically per file.
pub fn save_adapters(
    linears: &[&AdaptedLinear],
    cfg: &LoraConfig,
    dir: &Path,
) -> Result<(), WeightError> {
    let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for linear in linears {
        let Some(adapter) = linear.adapter() else {
            return Err(WeightError::Unsupported {
                path: dir.to_path_buf(),
                reason: format!("{} has no adapter to save", linear.key()),
            });
        };
        let (a, b) = adapter.tensors();
        let (ka, kb) = adapter_keys(linear.key());
        for (k, t) in [(ka, a), (kb, b)] {
            let shape = t.dims().to_vec();
            let bytes = host_f32(t, dir)?
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect();
            buffers.push((k, shape, bytes));
        }
    }
    let views = buffers
        .iter()
        .map(|(k, shape, bytes)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|v| (k.clone(), v))
                .map_err(|e| io_err(dir, e))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let bytes = safetensors::serialize(views, None).map_err(|e| io_err(dir, e))?;
    let weights = dir.join(ADAPTER_WEIGHTS);
    write_atomic(&weights, &bytes).map_err(|e| io_err(&weights, e))?;
    let config = json!({
        "peft_type": "LORA",
        "r": cfg.rank,
        "lora_alpha": cfg.alpha,
        "target_modules": "all-linear",
        "init_lora_weights": "gaussian",
        "bias": "none",
        "lora_dropout": 0.0,
        "deltavla_seed": cfg.seed,
    });
    let config_path = dir.join(ADAPTER_CONFIG);
    let text = serde_json::to_vec_pretty(&config).map_err(|e| io_err(&config_path, e))?;
    write_atomic(&config_path, &text).map_err(|e| io_err(&config_path, e))
}

/// The rank and α of an adapter directory.
pub fn read_adapter_config(dir: &Path) -> Result<LoraConfig, WeightError> {
    let path = dir.join(ADAPTER_CONFIG);
    let text = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    let json: Value = serde_json::from_slice(&text).map_err(|e| io_err(&path, e))?;
    let bad = |what: &str| WeightError::Unsupported {
        path: path.clone(),
        reason: what.to_string(),
    };
    if json["peft_type"].as_str() != Some("LORA") {
        return Err(bad("peft_type is not \"LORA\""));
    }
    let rank = json["r"]
        .as_u64()
        .filter(|&r| r > 0)
        .ok_or_else(|| bad("r is not a positive integer"))?;
    let alpha = json["lora_alpha"]
        .as_f64()
        .ok_or_else(|| bad("lora_alpha is not a number"))?;
    Ok(LoraConfig {
        rank: rank as usize,
        alpha,
        // Only our own files record the seed A was drawn with; it does not affect loading.
        seed: json["deltavla_seed"].as_u64().unwrap_or(0),
    })
}

/// Loads `dir`'s adapters into `linears`, every one of which must have exactly one pair in the file.
/// Adapters of the layers named in `ignored` (layers the model never computes) may be present and are not
/// loaded.
pub fn load_adapters(
    linears: Vec<&mut AdaptedLinear>,
    dir: &Path,
    ignored: &[String],
) -> Result<LoraConfig, WeightError> {
    let cfg = read_adapter_config(dir)?;
    let path = dir.join(ADAPTER_WEIGHTS);
    let file = Checkpoint::open(&path)?;
    let mut problems = Vec::new();
    let mut expected = std::collections::BTreeSet::new();
    let mut loaded = Vec::new();
    for linear in linears {
        let (ka, kb) = adapter_keys(linear.key());
        expected.insert(ka.clone());
        expected.insert(kb.clone());
        let [inputs, outputs] = linear.input_output();
        match (file.tensors.get(&ka), file.tensors.get(&kb)) {
            (Some(a), Some(b)) if a.shape == [cfg.rank, inputs] && b.shape == [outputs, cfg.rank] => {
                loaded.push((linear, a.values.clone(), b.values.clone()));
            }
            (Some(a), Some(b)) => problems.push(format!(
                "  mis-shaped: {}: A {:?}, B {:?}; the layer needs A [{}, {inputs}], B [{outputs}, {}]",
                linear.key(),
                a.shape,
                b.shape,
                cfg.rank,
                cfg.rank
            )),
            _ => problems.push(format!("  missing:    adapter of {}", linear.key())),
        }
    }
    for layer in ignored {
        let (ka, kb) = adapter_keys(layer);
        expected.insert(ka);
        expected.insert(kb);
    }
    for key in file.tensors.keys().filter(|k| !expected.contains(*k)) {
        problems.push(format!("  unexpected: {key}"));
    }
    if !problems.is_empty() {
        return Err(WeightError::Mismatch {
            path,
            summary: format!("{} problems", problems.len()),
            details: problems.join("\n"),
        });
    }
    for (linear, a, b) in loaded {
        let device = linear.device();
        let [inputs, outputs] = linear.input_output();
        let a = Tensor::from_data(TensorData::new(a, [cfg.rank, inputs]), &device);
        let b = Tensor::from_data(TensorData::new(b, [outputs, cfg.rank]), &device);
        linear.set_adapter(a, b, cfg.scale());
    }
    Ok(cfg)
}

/// What [`write_merged`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct MergeReport {
    pub merged_tensors: usize,
    pub copied_files: usize,
}

/// Writes `base` with `adapters` folded in to `out` (a new directory, or one [`write_merged`] wrote
/// before), computing each merged weight on `device`.
pub fn write_merged(
    base: &HfCheckpoint,
    adapters: &Path,
    out: &Path,
    device: &Device,
) -> Result<MergeReport, WeightError> {
    let cfg = read_adapter_config(adapters)?;
    let adapter_path = adapters.join(ADAPTER_WEIGHTS);
    let file = Checkpoint::open(&adapter_path)?;
    // layer key → (A, B)
    let mut pairs: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for key in file.tensors.keys() {
        let layer = key
            .strip_prefix(PEFT_PREFIX)
            .and_then(|k| k.strip_suffix(".lora_A.weight"));
        if let Some(layer) = layer {
            pairs.insert(layer.to_string(), (0, 0));
        }
    }
    for layer in pairs.keys() {
        let (ka, kb) = adapter_keys(layer);
        let weight_key = format!("{layer}.weight");
        let fits = match (
            file.tensors.get(&ka),
            file.tensors.get(&kb),
            base.shape(&weight_key),
        ) {
            (Some(a), Some(b), Some(w)) => {
                a.shape == [cfg.rank, w[1]] && b.shape == [w[0], cfg.rank] && w.len() == 2
            }
            _ => false,
        };
        if !fits {
            return Err(WeightError::Mismatch {
                path: adapter_path.clone(),
                summary: "an adapter does not fit the base checkpoint".into(),
                details: format!(
                    "  {layer}: A/B missing or not matching {weight_key} of {}",
                    base.location().display()
                ),
            });
        }
    }
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let shards = base.files();
    let mut merged_tensors = 0;
    for shard in &shards {
        let Some(name) = shard.file_name().map(PathBuf::from) else {
            return Err(io_err(shard, "a shard path without a file name"));
        };
        let target = out.join(&name);
        let temporary = out.join(format!(".{}.{}.tmp", name.display(), std::process::id()));
        std::fs::copy(shard, &temporary).map_err(|e| io_err(&temporary, e))?;
        let mut writer = OpenOptions::new()
            .write(true)
            .open(&temporary)
            .map_err(|e| io_err(&temporary, e))?;
        for layer in pairs.keys() {
            let weight_key = format!("{layer}.weight");
            let Some((file_of, offset, len)) = base.placement(&weight_key) else {
                continue;
            };
            if file_of != shard.as_path() {
                continue;
            }
            let (ka, kb) = adapter_keys(layer);
            let (a, b) = (&file.tensors[&ka], &file.tensors[&kb]);
            let (Some(shape), Some(dtype)) = (base.shape(&weight_key), base.dtype(&weight_key))
            else {
                return Err(io_err(
                    shard,
                    format!("{weight_key}: no shape or dtype in the header"),
                ));
            };
            let w = Tensor::<2>::from_data(
                TensorData::new(base.read(&weight_key)?, [shape[0], shape[1]]),
                device,
            );
            let a_t = Tensor::<2>::from_data(
                TensorData::new(a.values.clone(), [a.shape[0], a.shape[1]]),
                device,
            );
            let b_t = Tensor::<2>::from_data(
                TensorData::new(b.values.clone(), [b.shape[0], b.shape[1]]),
                device,
            );
            let merged = host_f32(w + b_t.matmul(a_t).mul_scalar(cfg.scale()), &target)?;
            let bytes = encode(&merged, dtype);
            if bytes.len() != len {
                return Err(io_err(
                    shard,
                    format!("{weight_key}: {} bytes to write into {len}", bytes.len()),
                ));
            }
            writer
                .seek(SeekFrom::Start(offset))
                .and_then(|_| writer.write_all(&bytes))
                .map_err(|e| io_err(&temporary, e))?;
            merged_tensors += 1;
        }
        writer.sync_all().map_err(|e| io_err(&temporary, e))?;
        drop(writer);
        std::fs::rename(&temporary, &target).map_err(|e| io_err(&target, e))?;
    }
    if merged_tensors != pairs.len() {
        return Err(io_err(base.location(), "an adapted weight is in no shard"));
    }
    // Everything else in the directory (index, config.json, tokenizer files) as it is.
    let mut copied_files = shards.len();
    let entries = std::fs::read_dir(base.location()).map_err(|e| io_err(base.location(), e))?;
    for entry in entries {
        let path = entry.map_err(|e| io_err(base.location(), e))?.path();
        if !path.is_file() || shards.contains(&path) {
            continue;
        }
        if let Some(name) = path.file_name() {
            let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
            write_atomic(&out.join(name), &bytes).map_err(|e| io_err(&out.join(name), e))?;
            copied_files += 1;
        }
    }
    Ok(MergeReport {
        merged_tensors,
        copied_files,
    })
}

/// Little-endian bytes of `values` in a safetensors dtype (bf16 and f16 rounded to nearest even).
fn encode(values: &[f32], dtype: &str) -> Vec<u8> {
    match dtype {
        "BF16" => values
            .iter()
            .flat_map(|&x| half::bf16::from_f32(x).to_le_bytes())
            .collect(),
        "F16" => values
            .iter()
            .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
            .collect(),
        _ => values.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}
