//! Llama-2 as `transformers` 4.40.1 (`LlamaForCausalLM`) computes it: token embedding, pre-norm decoder
//! layers (RMSNorm → self-attention with rotary embeddings → residual, RMSNorm → SwiGLU MLP → residual), a
//! final RMSNorm and an untied `lm_head`. The causal attention runs through the project's fused masked
//! attention (`deltavla_kernels::attention`, a one-token-per-group lower-triangular layout), so training
//! gets its memory-efficient backward and tile skipping. Keys are the checkpoint's
//! (`model.layers.N.self_attn.q_proj.weight`, …) under a prefix (`language_model` in OpenVLA).
//!
//! # Shapes
//! - [`Llama::hidden_states`]: input embeddings `[B, S, H]` → last hidden state `[B, S, H]` (after the
//!   final norm); [`Llama::logits`]: `[B, S, H]` → `[B, S, vocab]`

use burn::module::Param;
use burn::prelude::*;
use burn::tensor::activation::silu;
use burn::tensor::FloatDType;
use deltavla_kernels::attention::{fused_masked_attention, AttentionLayout, GroupMask};
use serde_json::Value;

use crate::layers::{as_float, float_dtype};
use crate::lora::{AdaptedLinear, LoraConfig};
use crate::weights::{key, WeightSource};

/// The fields of a Hugging Face `LlamaConfig` the model depends on.
#[derive(Debug, Clone, PartialEq)]
pub struct LlamaConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    pub max_positions: usize,
}

impl LlamaConfig {
    /// Llama-2-7B with a vocabulary of `vocab_size` rows (OpenVLA pads 32,000 + 1 to 32,064).
    pub fn llama2_7b(vocab_size: usize) -> LlamaConfig {
        LlamaConfig {
            vocab_size,
            ..LlamaConfig::transformers_defaults()
        }
    }

    /// `transformers.LlamaConfig()`'s defaults (which are Llama-2-7B's sizes): a `config.json` that omits
    /// a field means this value, as `from_pretrained` reads it.
    fn transformers_defaults() -> LlamaConfig {
        LlamaConfig {
            vocab_size: 32000,
            hidden_size: 4096,
            intermediate_size: 11008,
            layers: 32,
            heads: 32,
            kv_heads: 32,
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            max_positions: 2048,
        }
    }

    /// Reads a `config.json` object (or OpenVLA's `text_config`), with `transformers`' defaults for absent
    /// fields. Refuses what this port does not compute (RoPE scaling, attention bias, tensor-parallel
    /// pretraining splits, tied embeddings).
    pub fn from_hf(json: &Value) -> Result<LlamaConfig, String> {
        let d = LlamaConfig::transformers_defaults();
        let size = |name: &str, default: usize| -> Result<usize, String> {
            match &json[name] {
                Value::Null => Ok(default),
                v => v
                    .as_u64()
                    .map(|v| v as usize)
                    .ok_or_else(|| format!("{name} is not a non-negative integer")),
            }
        };
        let float = |name: &str, default: f64| -> Result<f64, String> {
            match &json[name] {
                Value::Null => Ok(default),
                v => v.as_f64().ok_or_else(|| format!("{name} is not a number")),
            }
        };
        if let Some(t) = json.get("model_type").and_then(Value::as_str) {
            if t != "llama" {
                return Err(format!("model_type is '{t}', not 'llama'"));
            }
        }
        if !json["rope_scaling"].is_null() {
            return Err("rope_scaling is set; only plain rotary embeddings are supported".into());
        }
        if json["attention_bias"].as_bool() == Some(true) {
            return Err("attention_bias = true is not supported".into());
        }
        if json["tie_word_embeddings"].as_bool() == Some(true) {
            return Err("tie_word_embeddings = true is not supported".into());
        }
        if size("pretraining_tp", 1)? != 1 {
            return Err("pretraining_tp other than 1 is not supported".into());
        }
        if let Some(act) = json.get("hidden_act").and_then(Value::as_str) {
            if act != "silu" {
                return Err(format!("hidden_act '{act}' is not supported (only silu)"));
            }
        }
        let heads = size("num_attention_heads", d.heads)?;
        let cfg = LlamaConfig {
            vocab_size: size("vocab_size", d.vocab_size)?,
            hidden_size: size("hidden_size", d.hidden_size)?,
            intermediate_size: size("intermediate_size", d.intermediate_size)?,
            layers: size("num_hidden_layers", d.layers)?,
            heads,
            kv_heads: size("num_key_value_heads", heads)?,
            rms_norm_eps: float("rms_norm_eps", d.rms_norm_eps)?,
            rope_theta: float("rope_theta", d.rope_theta)?,
            max_positions: size("max_position_embeddings", d.max_positions)?,
        };
        if cfg.heads == 0 || !cfg.hidden_size.is_multiple_of(cfg.heads) {
            return Err(format!(
                "hidden_size {} is not a multiple of num_attention_heads {}",
                cfg.hidden_size, cfg.heads
            ));
        }
        if cfg.kv_heads == 0 || !cfg.heads.is_multiple_of(cfg.kv_heads) {
            return Err(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                cfg.heads, cfg.kv_heads
            ));
        }
        if !cfg.head_dim().is_multiple_of(2) {
            return Err(format!("head dim {} is odd", cfg.head_dim()));
        }
        Ok(cfg)
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.heads
    }
}

/// `LlamaRMSNorm`: `w · x / sqrt(mean(x²) + eps)` over the last axis.
#[derive(Module, Debug)]
struct RmsNorm {
    weight: Param<Tensor<1>>,
    eps: f64,
}

impl RmsNorm {
    fn load(ws: &mut WeightSource, prefix: &str, dim: usize, eps: f64) -> RmsNorm {
        RmsNorm {
            weight: ws.param(&key(prefix, "weight"), [dim]),
            eps,
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let var = x.clone().powi_scalar(2).mean_dim(2);
        x / (var + self.eps).sqrt() * self.weight.val().unsqueeze()
    }
}

#[derive(Module, Debug)]
struct Layer {
    input_layernorm: RmsNorm,
    q_proj: AdaptedLinear,
    k_proj: AdaptedLinear,
    v_proj: AdaptedLinear,
    o_proj: AdaptedLinear,
    post_attention_layernorm: RmsNorm,
    gate_proj: AdaptedLinear,
    up_proj: AdaptedLinear,
    down_proj: AdaptedLinear,
    heads: usize,
    kv_heads: usize,
}

/// The rotary tables of one sequence length, `[S, head_dim]` each.
struct Rotary {
    cos: Tensor<2>,
    sin: Tensor<2>,
}

impl Rotary {
    /// `inv_freq[i] = θ^(−2i/d)`, angle `p · inv_freq`, duplicated over both halves (transformers'
    /// `cat((freqs, freqs))`). Computed in f64 on the host, then rounded once.
    fn new(seq: usize, head_dim: usize, theta: f64, device: &Device) -> Rotary {
        let half = head_dim / 2;
        let mut cos = Vec::with_capacity(seq * head_dim);
        let mut sin = Vec::with_capacity(seq * head_dim);
        for p in 0..seq {
            for j in 0..head_dim {
                let i = j % half;
                let angle = p as f64 / theta.powf((2 * i) as f64 / head_dim as f64);
                cos.push(angle.cos() as f32);
                sin.push(angle.sin() as f32);
            }
        }
        Rotary {
            cos: Tensor::from_data(TensorData::new(cos, [seq, head_dim]), device),
            sin: Tensor::from_data(TensorData::new(sin, [seq, head_dim]), device),
        }
    }

    /// `x · cos + rotate_half(x) · sin` on `[B, H, S, D]`, `rotate_half(x) = [−x₂, x₁]`.
    fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        let d = x.dims()[3];
        let (x1, x2) = (
            x.clone().slice_dim(3, 0..d / 2),
            x.clone().slice_dim(3, d / 2..d),
        );
        let rotated = Tensor::cat(vec![x2.neg(), x1], 3);
        x * self.cos.clone().unsqueeze() + rotated * self.sin.clone().unsqueeze()
    }
}

impl Layer {
    fn load(ws: &mut WeightSource, prefix: &str, cfg: &LlamaConfig) -> Layer {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        let kv = cfg.kv_heads * cfg.head_dim();
        let lin = |ws: &mut WeightSource, name: &str, inputs: usize, outputs: usize| {
            AdaptedLinear::load(ws, &key(prefix, name), inputs, outputs, false)
        };
        Layer {
            input_layernorm: RmsNorm::load(
                ws,
                &key(prefix, "input_layernorm"),
                h,
                cfg.rms_norm_eps,
            ),
            q_proj: lin(ws, "self_attn.q_proj", h, h),
            k_proj: lin(ws, "self_attn.k_proj", h, kv),
            v_proj: lin(ws, "self_attn.v_proj", h, kv),
            o_proj: lin(ws, "self_attn.o_proj", h, h),
            post_attention_layernorm: RmsNorm::load(
                ws,
                &key(prefix, "post_attention_layernorm"),
                h,
                cfg.rms_norm_eps,
            ),
            gate_proj: lin(ws, "mlp.gate_proj", h, i),
            up_proj: lin(ws, "mlp.up_proj", h, i),
            down_proj: lin(ws, "mlp.down_proj", i, h),
            heads: cfg.heads,
            kv_heads: cfg.kv_heads,
        }
    }

    fn attention(&self, x: Tensor<3>, rotary: &Rotary, layout: &AttentionLayout) -> Tensor<3> {
        let [b, s, h] = x.dims();
        let hd = h / self.heads;
        let split = |y: Tensor<3>, heads: usize| -> Tensor<4> {
            y.reshape([b, s, heads, hd]).swap_dims(1, 2)
        };
        let q = rotary.apply(split(self.q_proj.forward(x.clone()), self.heads));
        let k = rotary.apply(split(self.k_proj.forward(x.clone()), self.kv_heads));
        let v = split(self.v_proj.forward(x), self.kv_heads);
        let (k, v) = (self.repeat_kv(k), self.repeat_kv(v));
        let out = match fused_masked_attention(q, k, v, layout) {
            Ok(out) => out,
            // The layout is built from these very dims in `hidden_states`; a mismatch is a bug here.
            Err(err) => panic!("Llama attention: {err}"),
        };
        self.o_proj.forward(out.swap_dims(1, 2).reshape([b, s, h]))
    }

    /// Grouped-query attention: each key/value head serves `heads / kv_heads` consecutive query heads.
    fn repeat_kv(&self, x: Tensor<4>) -> Tensor<4> {
        let n_rep = self.heads / self.kv_heads;
        if n_rep == 1 {
            return x;
        }
        let [b, kv, s, d] = x.dims();
        x.unsqueeze_dim::<5>(2)
            .expand([b, kv, n_rep, s, d])
            .reshape([b, kv * n_rep, s, d])
    }

    fn forward(&self, x: Tensor<3>, rotary: &Rotary, layout: &AttentionLayout) -> Tensor<3> {
        let x = x.clone() + self.attention(self.input_layernorm.forward(x), rotary, layout);
        let normed = self.post_attention_layernorm.forward(x.clone());
        let mlp = self
            .down_proj
            .forward(silu(self.gate_proj.forward(normed.clone())) * self.up_proj.forward(normed));
        x + mlp
    }

    fn linears(&self) -> [&AdaptedLinear; 7] {
        [
            &self.q_proj,
            &self.k_proj,
            &self.v_proj,
            &self.o_proj,
            &self.gate_proj,
            &self.up_proj,
            &self.down_proj,
        ]
    }

    fn linears_mut(&mut self) -> [&mut AdaptedLinear; 7] {
        [
            &mut self.q_proj,
            &mut self.k_proj,
            &mut self.v_proj,
            &mut self.o_proj,
            &mut self.gate_proj,
            &mut self.up_proj,
            &mut self.down_proj,
        ]
    }
}

/// `LlamaForCausalLM`.
#[derive(Module, Debug)]
pub struct Llama {
    embed_tokens: Param<Tensor<2>>,
    layers: Vec<Layer>,
    norm: RmsNorm,
    /// `lm_head.weight` transposed, `[H, vocab]`. Not adapted: PEFT's `all-linear` leaves the output layer.
    lm_head_t: Param<Tensor<2>>,
    head_dim: usize,
    rope_theta: f64,
}

impl Llama {
    /// Builds the model from `prefix.model.*` and `prefix.lm_head.weight`.
    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &LlamaConfig) -> Llama {
        let (v, h) = (cfg.vocab_size, cfg.hidden_size);
        let model = key(prefix, "model");
        Llama {
            embed_tokens: ws.param(&key(&model, "embed_tokens.weight"), [v, h]),
            layers: (0..cfg.layers)
                .map(|i| Layer::load(ws, &key(&model, &format!("layers.{i}")), cfg))
                .collect(),
            norm: RmsNorm::load(ws, &key(&model, "norm"), h, cfg.rms_norm_eps),
            lm_head_t: Param::from_tensor(
                ws.tensor(&key(prefix, "lm_head.weight"), [v, h])
                    .transpose(),
            ),
            head_dim: cfg.head_dim(),
            rope_theta: cfg.rope_theta,
        }
    }

    /// Token embeddings `[B, S, H]` of `ids` (`[B, S]`, each below the vocabulary size).
    pub fn embed(&self, ids: Tensor<2, Int>) -> Tensor<3> {
        let [b, s] = ids.dims();
        let h = self.embed_tokens.val().dims()[1];
        let rows = self.embed_tokens.val().select(0, ids.reshape([b * s]));
        as_float(rows, FloatDType::F32).reshape([b, s, h])
    }

    /// Stores the frozen pretrained tensors that make up nearly all of its size — the token embedding,
    /// `lm_head` and every adapted layer's base weight — as `dtype` (f16 halves them); norms, rotary
    /// tables and adapters stay f32, and activations are f32 between layers.
    pub fn store_frozen_as(mut self, dtype: FloatDType) -> Llama {
        for linear in self.linears_mut() {
            linear.store_base_as(dtype);
        }
        self.embed_tokens = self.embed_tokens.map(|t| as_float(t, dtype));
        self.lm_head_t = self.lm_head_t.map(|t| as_float(t, dtype));
        self
    }

    pub fn vocab_size(&self) -> usize {
        self.embed_tokens.val().dims()[0]
    }

    /// The causal layout of a sequence of `seq` tokens: token i attends to keys 0..=i.
    pub fn causal_layout(seq: usize, head_dim: usize) -> AttentionLayout {
        let allowed = (0..seq * seq).map(|p| p % seq <= p / seq).collect();
        let mask = GroupMask {
            group_of: (0..seq as u32).collect(),
            groups: seq,
            allowed,
        };
        match AttentionLayout::new(mask, head_dim) {
            Ok(layout) => layout,
            // Every row of a lower-triangular mask has its diagonal: the layout is always valid.
            Err(err) => panic!("causal layout: {err}"),
        }
    }

    /// The last hidden state (after the final norm) of the input embeddings.
    pub fn hidden_states(&self, embeds: Tensor<3>) -> Tensor<3> {
        let s = embeds.dims()[1];
        self.hidden_states_with_layout(embeds, &Llama::causal_layout(s, self.head_dim))
    }

    /// The last hidden state with another attention layout than the causal one (ΔVLA's policy runs the
    /// LM under CV-Atten); rotary positions are still 0..S.
    pub fn hidden_states_with_layout(
        &self,
        embeds: Tensor<3>,
        layout: &AttentionLayout,
    ) -> Tensor<3> {
        let s = embeds.dims()[1];
        let device = embeds.device();
        let rotary = Rotary::new(s, self.head_dim, self.rope_theta, &device);
        let mut x = embeds;
        for layer in &self.layers {
            x = layer.forward(x, &rotary, layout);
        }
        self.norm.forward(x)
    }

    pub fn hidden_size(&self) -> usize {
        self.embed_tokens.val().dims()[1]
    }

    pub fn head_dim(&self) -> usize {
        self.head_dim
    }

    /// Freezes every pretrained tensor and attaches a LoRA adapter to each linear layer (not `lm_head`).
    pub fn attach_lora(self, cfg: &LoraConfig) -> Llama {
        let mut lm = self.no_grad();
        crate::lora::attach_all(lm.linears_mut(), cfg);
        lm
    }

    pub fn logits(&self, hidden: Tensor<3>) -> Tensor<3> {
        let [b, s, h] = hidden.dims();
        let head = self.lm_head_t.val();
        let v = head.dims()[1];
        let stored = float_dtype(head.dtype());
        let logits = as_float(hidden.reshape([b * s, h]), stored).matmul(head);
        as_float(logits, FloatDType::F32).reshape([b, s, v])
    }

    pub fn linears(&self) -> Vec<&AdaptedLinear> {
        self.layers.iter().flat_map(|l| l.linears()).collect()
    }

    pub fn linears_mut(&mut self) -> Vec<&mut AdaptedLinear> {
        self.layers
            .iter_mut()
            .flat_map(|l| l.linears_mut())
            .collect()
    }
}
