//! timm's `VisionTransformer` (0.9.10) as OpenVLA's Prismatic vision backbone uses it, for the two ids it
//! fuses: DINOv2-L/14 with 4 register tokens (`vit_large_patch14_reg4_dinov2.lvd142m`) and SigLIP-SO400M/14
//! (`vit_so400m_patch14_siglip_224`), at OpenVLA's 224-px input.
//!
//! The semantics it shares with the project's Depth-Anything DINOv2 (`dinov2.rs`): patch-embedding conv,
//! pre-norm blocks with an exact-GELU MLP, LayerNorm eps 1e-6, unmasked softmax attention with
//! `1/sqrt(head_dim)`. What differs, and why this is a second file rather than options on that one:
//! - tokens are `[class?, registers…, patches]` and with `no_embed_class` (DINOv2-reg) the position
//!   embedding covers the patches only, added *before* the prefix tokens are prepended; SigLIP has no
//!   class token at all; no position-embedding interpolation (OpenVLA's input is always `img_size`);
//! - LayerScale is keyed `ls1.scale_factor` (OpenVLA renames timm's `gamma`) and SigLIP has none;
//! - the features are `get_intermediate_layers(n={depth-2})`: the raw output of the second-to-last block,
//!   patch tokens only, *without* the final norm. The last block, the final norm and SigLIP's attention-pool
//!   head are in the checkpoint but never computed; they are checked on loading and not kept;
//! - its linear layers can carry LoRA adapters (`lora.rs`).
//!
//! # Shapes
//! - input `[B, 3, img, img]` normalised RGB; output `[B, (img/patch)², dim]`

use burn::module::Param;
use burn::prelude::*;
use deltavla_kernels::activation::gelu;

use deltavla_kernels::attention::AttentionLayout;

use crate::layers::{qkv_masked_attention, qkv_self_attention, Conv2d, LayerNorm};
use crate::lora::{AdaptedLinear, LoraConfig};
use crate::weights::{key, WeightSource};

/// A timm ViT's structure.
#[derive(Debug, Clone, PartialEq)]
pub struct TimmVitConfig {
    pub timm_id: String,
    pub patch: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    /// `int(dim · mlp_ratio)`, as timm rounds it.
    pub mlp_hidden: usize,
    pub img_size: usize,
    pub class_token: bool,
    pub registers: usize,
    pub layer_scale: bool,
    /// The checkpoint holds an attention-pool head (`global_pool='map'`), unused by OpenVLA.
    pub attention_pool: bool,
    pub mlp_ratio: f64,
}

pub const DINOV2_REG4_ID: &str = "vit_large_patch14_reg4_dinov2.lvd142m";
pub const SIGLIP_SO400M_ID: &str = "vit_so400m_patch14_siglip_224";

impl TimmVitConfig {
    /// The architecture timm builds for `timm_id` at `img_size` (only OpenVLA's two ids are known).
    pub fn for_timm_id(timm_id: &str, img_size: usize) -> Option<TimmVitConfig> {
        let (dim, depth, heads, mlp_ratio, dino) = match timm_id {
            DINOV2_REG4_ID => (1024, 24, 16, 4.0, true),
            SIGLIP_SO400M_ID => (1152, 27, 16, 3.7362, false),
            _ => return None,
        };
        let cfg = TimmVitConfig {
            timm_id: timm_id.to_string(),
            patch: 14,
            dim,
            depth,
            heads,
            mlp_hidden: 0,
            img_size,
            class_token: dino,
            registers: if dino { 4 } else { 0 },
            layer_scale: dino,
            attention_pool: !dino,
            mlp_ratio,
        };
        Some(cfg.with_size(dim, depth, heads))
    }

    /// The same family at another width/depth (timm's `embed_dim`/`depth`/`num_heads` overrides).
    pub fn with_size(mut self, dim: usize, depth: usize, heads: usize) -> TimmVitConfig {
        self.dim = dim;
        self.depth = depth;
        self.heads = heads;
        self.mlp_hidden = (dim as f64 * self.mlp_ratio) as usize;
        self
    }

    pub fn grid(&self) -> usize {
        self.img_size / self.patch
    }

    pub fn prefix_tokens(&self) -> usize {
        usize::from(self.class_token) + self.registers
    }

    /// The block whose output is the feature (`depth - 2`).
    pub fn feature_block(&self) -> usize {
        self.depth.saturating_sub(2)
    }
}

#[derive(Module, Debug)]
struct Attention {
    qkv: AdaptedLinear,
    proj: AdaptedLinear,
    heads: usize,
}

impl Attention {
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.proj
            .forward(qkv_self_attention(self.qkv.forward(x), self.heads))
    }

    /// The same attention restricted by a token-group layout (the fused masked-attention op).
    fn forward_masked(&self, x: Tensor<3>, layout: &AttentionLayout) -> Tensor<3> {
        self.proj.forward(qkv_masked_attention(
            self.qkv.forward(x),
            self.heads,
            layout,
        ))
    }
}

/// timm's `Mlp`: fc1 → exact GELU → fc2.
#[derive(Module, Debug)]
pub(crate) struct Mlp {
    fc1: AdaptedLinear,
    fc2: AdaptedLinear,
}

impl Mlp {
    fn load(ws: &mut WeightSource, prefix: &str, dim: usize, hidden: usize) -> Mlp {
        Mlp {
            fc1: AdaptedLinear::load(ws, &key(prefix, "fc1"), dim, hidden, true),
            fc2: AdaptedLinear::load(ws, &key(prefix, "fc2"), hidden, dim, true),
        }
    }

    pub(crate) fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(gelu(self.fc1.forward(x)))
    }

    /// A new, trainable MLP with this one's current values (an expert initialised from the pretrained one),
    /// its layers keyed under `prefix`.
    pub(crate) fn copied(&self, prefix: &str) -> Mlp {
        Mlp {
            fc1: self.fc1.copied(&key(prefix, "fc1")),
            fc2: self.fc2.copied(&key(prefix, "fc2")),
        }
    }

    pub(crate) fn linears(&self) -> [&AdaptedLinear; 2] {
        [&self.fc1, &self.fc2]
    }
}

/// `y · γ` with LayerScale, `y` without.
fn scaled(y: Tensor<3>, ls: &Option<Param<Tensor<1>>>) -> Tensor<3> {
    match ls {
        Some(g) => y * g.val().unsqueeze(),
        None => y,
    }
}

#[derive(Module, Debug)]
pub(crate) struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Option<Param<Tensor<1>>>,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Option<Param<Tensor<1>>>,
}

impl Block {
    fn load(ws: &mut WeightSource, prefix: &str, cfg: &TimmVitConfig) -> Block {
        let c = cfg.dim;
        let scale = |ws: &mut WeightSource, name: &str| {
            cfg.layer_scale
                .then(|| ws.param(&key(prefix, &format!("{name}.scale_factor")), [c]))
        };
        Block {
            norm1: LayerNorm::load(ws, &key(prefix, "norm1"), c, 1e-6),
            attn: Attention {
                qkv: AdaptedLinear::load(ws, &key(prefix, "attn.qkv"), c, 3 * c, true),
                proj: AdaptedLinear::load(ws, &key(prefix, "attn.proj"), c, c, true),
                heads: cfg.heads,
            },
            ls1: scale(ws, "ls1"),
            norm2: LayerNorm::load(ws, &key(prefix, "norm2"), c, 1e-6),
            mlp: Mlp::load(ws, &key(prefix, "mlp"), c, cfg.mlp_hidden),
            ls2: scale(ws, "ls2"),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = x.clone() + scaled(self.attn.forward(self.norm1.forward(x)), &self.ls1);
        let mlp = self.mlp.forward(self.norm2.forward(x.clone()));
        x + scaled(mlp, &self.ls2)
    }

    /// PWKE's block (Eqs. 1–3) over `[observation tokens, region tokens, world tokens]`: attention
    /// restricted by `layout`; the first `split` tokens (observation + region) through this block's
    /// pretrained MLP (FFN-R) with their normed input FiLM-modulated, `(1 + γ) ⊙ x + β`; the rest (world)
    /// through `world_ffn` (FFN-W). LayerScale applies to both streams.
    pub(crate) fn forward_streams(
        &self,
        x: Tensor<3>,
        layout: &AttentionLayout,
        split: usize,
        film: Option<&(Tensor<3>, Tensor<3>)>,
        world_ffn: &Mlp,
    ) -> Tensor<3> {
        let x = x.clone()
            + scaled(
                self.attn.forward_masked(self.norm1.forward(x), layout),
                &self.ls1,
            );
        let normed = self.norm2.forward(x.clone());
        let s = normed.dims()[1];
        let mut region = normed.clone().slice_dim(1, 0..split);
        if let Some((gamma, beta)) = film {
            region = region * gamma.clone().add_scalar(1.0) + beta.clone();
        }
        let mut parts = vec![self.mlp.forward(region)];
        if split < s {
            parts.push(world_ffn.forward(normed.slice_dim(1, split..s)));
        }
        x + scaled(Tensor::cat(parts, 1), &self.ls2)
    }

    pub(crate) fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    fn linears_mut(&mut self) -> [&mut AdaptedLinear; 4] {
        [
            &mut self.attn.qkv,
            &mut self.attn.proj,
            &mut self.mlp.fc1,
            &mut self.mlp.fc2,
        ]
    }

    fn linears(&self) -> [&AdaptedLinear; 4] {
        [
            &self.attn.qkv,
            &self.attn.proj,
            &self.mlp.fc1,
            &self.mlp.fc2,
        ]
    }
}

/// A timm ViT truncated after its feature block.
#[derive(Module, Debug)]
pub struct TimmVit {
    patch_embed: Conv2d,
    cls_token: Option<Param<Tensor<3>>>,
    reg_token: Option<Param<Tensor<3>>>,
    pos_embed: Param<Tensor<3>>,
    blocks: Vec<Block>,
    patch: usize,
    dim: usize,
    img_size: usize,
    prefix_tokens: usize,
    /// Keys of the checkpoint's linear layers that are never computed (the blocks after the feature block,
    /// SigLIP's pooling head): adapters for them, which PEFT's `all-linear` creates, are accepted and
    /// ignored.
    #[module(skip)]
    unused_linears: Vec<String>,
}

impl TimmVit {
    /// Builds the ViT from the tensors under `prefix` (`vision_backbone.featurizer`), checking (not
    /// keeping) the blocks after the feature block, the final norm and an attention-pool head.
    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &TimmVitConfig) -> TimmVit {
        let c = cfg.dim;
        let grid = cfg.grid();
        let vit = TimmVit {
            cls_token: cfg
                .class_token
                .then(|| ws.param(&key(prefix, "cls_token"), [1, 1, c])),
            reg_token: (cfg.registers > 0)
                .then(|| ws.param(&key(prefix, "reg_token"), [1, cfg.registers, c])),
            // Patches only: DINOv2-reg is `no_embed_class` and SigLIP has no class token.
            pos_embed: ws.param(&key(prefix, "pos_embed"), [1, grid * grid, c]),
            patch_embed: Conv2d::patch_embedding(ws, prefix, c, cfg.patch),
            blocks: (0..=cfg.feature_block())
                .map(|i| Block::load(ws, &key(prefix, &format!("blocks.{i}")), cfg))
                .collect(),
            patch: cfg.patch,
            dim: c,
            img_size: cfg.img_size,
            prefix_tokens: cfg.prefix_tokens(),
            unused_linears: Vec::new(),
        };
        let before = ws.requested().len();
        ws.skipping(|ws| {
            for i in cfg.feature_block() + 1..cfg.depth {
                Block::load(ws, &key(prefix, &format!("blocks.{i}")), cfg);
            }
            LayerNorm::load(ws, &key(prefix, "norm"), c, 1e-6);
            if cfg.attention_pool {
                let pool = key(prefix, "attn_pool");
                ws.tensor(&key(&pool, "latent"), [1, 1, c]);
                AdaptedLinear::load(ws, &key(&pool, "q"), c, c, true);
                AdaptedLinear::load(ws, &key(&pool, "kv"), c, 2 * c, true);
                AdaptedLinear::load(ws, &key(&pool, "proj"), c, c, true);
                LayerNorm::load(ws, &key(&pool, "norm"), c, 1e-6);
                AdaptedLinear::load(ws, &key(&pool, "mlp.fc1"), c, cfg.mlp_hidden, true);
                AdaptedLinear::load(ws, &key(&pool, "mlp.fc2"), cfg.mlp_hidden, c, true);
            }
        });
        let unused_linears = ws.requested()[before..]
            .iter()
            .filter(|(k, shape)| shape.len() == 2 && !k.ends_with("latent"))
            .filter_map(|(k, _)| k.strip_suffix(".weight").map(str::to_string))
            .collect();
        TimmVit {
            unused_linears,
            ..vit
        }
    }

    /// The computed blocks (up to the feature block).
    pub(crate) fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    pub fn device(&self) -> Device {
        self.pos_embed.val().device()
    }

    /// Patch tokens per picture.
    pub fn patches(&self) -> usize {
        self.pos_embed.val().dims()[1]
    }

    pub fn heads(&self) -> usize {
        self.blocks.first().map_or(1, |b| b.attn.heads)
    }

    /// Class and register tokens in front of the patches.
    pub fn prefix_tokens(&self) -> usize {
        self.prefix_tokens
    }

    pub fn unused_linears(&self) -> &[String] {
        &self.unused_linears
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn img_size(&self) -> usize {
        self.img_size
    }

    /// Patch embedding, position embedding on the patches, then the prefix tokens in front:
    /// `[B, prefix + N, C]`.
    pub(crate) fn prepare_tokens(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, _, h, w] = x.dims();
        let n = (h / self.patch) * (w / self.patch);
        let patches = self
            .patch_embed
            .forward(x)
            .reshape([b, self.dim, n])
            .swap_dims(1, 2)
            + self.pos_embed.val();
        let mut parts = Vec::with_capacity(3);
        if let Some(cls) = &self.cls_token {
            parts.push(cls.val().expand([b, 1, self.dim]));
        }
        if let Some(reg) = &self.reg_token {
            let r = reg.val().dims()[1];
            parts.push(reg.val().expand([b, r, self.dim]));
        }
        if parts.is_empty() {
            return patches;
        }
        parts.push(patches);
        Tensor::cat(parts, 1)
    }

    /// The feature block's raw output, patch tokens only: `[B, N, C]`. `x` must be `img_size` square.
    pub fn patch_features(&self, x: Tensor<4>) -> Tensor<3> {
        let mut tokens = self.prepare_tokens(x);
        for block in &self.blocks {
            tokens = block.forward(tokens);
        }
        let n = tokens.dims()[1];
        tokens.slice_dim(1, self.prefix_tokens..n)
    }

    /// Freezes every pretrained tensor and attaches a LoRA adapter to each computed linear layer.
    pub fn attach_lora(self, cfg: &LoraConfig) -> TimmVit {
        let mut vit = self.no_grad();
        crate::lora::attach_all(vit.linears_mut(), cfg);
        vit
    }

    /// Stores every computed linear layer's (frozen) base weight as `dtype`; patch embedding, positions,
    /// norms and LayerScale stay f32 (a few percent of the parameters).
    pub fn store_frozen_as(mut self, dtype: burn::tensor::FloatDType) -> TimmVit {
        for linear in self.linears_mut() {
            linear.store_base_as(dtype);
        }
        self
    }

    pub fn linears(&self) -> Vec<&AdaptedLinear> {
        self.blocks.iter().flat_map(|b| b.linears()).collect()
    }

    pub fn linears_mut(&mut self) -> Vec<&mut AdaptedLinear> {
        self.blocks
            .iter_mut()
            .flat_map(|b| b.linears_mut())
            .collect()
    }
}
