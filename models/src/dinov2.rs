//! DINOv2 ViT as used by Depth-Anything V2: patch 14, class token, learned position embedding interpolated
//! bicubically with DINOv2's `(grid + 0.1) / native` scale factor, pre-norm blocks with LayerScale, an exact
//! (erf) GELU MLP, LayerNorm eps 1e-6, no register tokens. Keys follow the official checkpoints
//! (`pretrained.blocks.N.attn.qkv.weight`, ...). Also the geometry encoder the trainer can start from.
//!
//! # Shapes
//! - input `[B, 3, H, W]` normalised RGB, H and W multiples of 14
//! - [`DinoV2::intermediate_layers`] → per requested block `(patch tokens [B, (H/14)·(W/14), C], class [B, C])`

use burn::module::Param;
use burn::prelude::*;
use deltavla_kernels::dense::Then;

use crate::layers::{qkv_self_attention, Conv2d, LayerNorm, Linear};
use crate::resample::bicubic_scale_factor;
use crate::weights::{key, WeightSource};

/// A DINOv2 size. `native_grid` is the patch grid the position embedding was trained at (518 / 14 = 37).
#[derive(Debug, Clone, PartialEq)]
pub struct DinoV2Config {
    pub patch: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
    pub native_grid: usize,
    pub layer_norm_eps: f64,
    pub interpolate_offset: f64,
}

impl DinoV2Config {
    fn official(dim: usize, depth: usize, heads: usize) -> DinoV2Config {
        DinoV2Config {
            patch: 14,
            dim,
            depth,
            heads,
            mlp_ratio: 4.0,
            native_grid: 37,
            layer_norm_eps: 1e-6,
            interpolate_offset: 0.1,
        }
    }

    pub fn vits() -> DinoV2Config {
        DinoV2Config::official(384, 12, 6)
    }

    pub fn vitb() -> DinoV2Config {
        DinoV2Config::official(768, 12, 12)
    }

    pub fn vitl() -> DinoV2Config {
        DinoV2Config::official(1024, 24, 16)
    }

    fn hidden(&self) -> usize {
        (self.dim as f64 * self.mlp_ratio) as usize
    }
}

#[derive(Module, Debug)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl Attention {
    /// `residual + scale · attention(x)`.
    fn forward_plus(&self, x: Tensor<3>, residual: Tensor<3>, scale: Tensor<1>) -> Tensor<3> {
        let attended = qkv_self_attention(self.qkv.forward(x), self.heads);
        self.proj
            .forward_then(attended, Then::plus_scaled(residual, scale))
    }
}

#[derive(Module, Debug)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Param<Tensor<1>>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Param<Tensor<1>>,
}

impl Block {
    fn load(ws: &mut WeightSource, prefix: &str, cfg: &DinoV2Config) -> Block {
        let (c, eps) = (cfg.dim, cfg.layer_norm_eps);
        Block {
            norm1: LayerNorm::load(ws, &key(prefix, "norm1"), c, eps),
            attn: Attention {
                qkv: Linear::load(ws, &key(prefix, "attn.qkv"), c, 3 * c, true),
                proj: Linear::load(ws, &key(prefix, "attn.proj"), c, c, true),
                heads: cfg.heads,
            },
            ls1: ws.param(&key(prefix, "ls1.gamma"), [c]),
            norm2: LayerNorm::load(ws, &key(prefix, "norm2"), c, eps),
            fc1: Linear::load(ws, &key(prefix, "mlp.fc1"), c, cfg.hidden(), true),
            fc2: Linear::load(ws, &key(prefix, "mlp.fc2"), cfg.hidden(), c, true),
            ls2: ws.param(&key(prefix, "ls2.gamma"), [c]),
        }
    }

    /// `x + ls1 · attn(norm1(x))`, then `+ ls2 · mlp(norm2(·))`, each residual and LayerScale applied in
    /// its output projection.
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = self
            .attn
            .forward_plus(self.norm1.forward(x.clone()), x, self.ls1.val());
        let hidden = self
            .fc1
            .forward_then(self.norm2.forward(x.clone()), Then::gelu());
        self.fc2
            .forward_then(hidden, Then::plus_scaled(x, self.ls2.val()))
    }
}

/// The DINOv2 encoder.
#[derive(Module, Debug)]
pub struct DinoV2 {
    patch_embed: Conv2d,
    cls_token: Param<Tensor<3>>,
    pos_embed: Param<Tensor<3>>,
    /// Only used by DINOv2's masked pre-training; kept so the checkpoint loads strictly.
    mask_token: Param<Tensor<2>>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    patch: usize,
    dim: usize,
    native_grid: usize,
    interpolate_offset: f64,
}

/// One tapped block's output after the final norm.
#[derive(Debug, Clone)]
pub struct LayerTokens {
    pub patches: Tensor<3>,
    pub class: Tensor<2>,
}

impl DinoV2 {
    /// Builds the encoder from the tensors under `prefix` (`pretrained` in Depth-Anything checkpoints).
    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &DinoV2Config) -> DinoV2 {
        let c = cfg.dim;
        let tokens = cfg.native_grid * cfg.native_grid + 1;
        DinoV2 {
            cls_token: ws.param(&key(prefix, "cls_token"), [1, 1, c]),
            pos_embed: ws.param(&key(prefix, "pos_embed"), [1, tokens, c]),
            mask_token: ws.param(&key(prefix, "mask_token"), [1, c]),
            patch_embed: Conv2d::patch_embedding(ws, prefix, c, cfg.patch),
            blocks: (0..cfg.depth)
                .map(|i| Block::load(ws, &key(prefix, &format!("blocks.{i}")), cfg))
                .collect(),
            norm: LayerNorm::load(ws, &key(prefix, "norm"), c, cfg.layer_norm_eps),
            patch: cfg.patch,
            dim: c,
            native_grid: cfg.native_grid,
            interpolate_offset: cfg.interpolate_offset,
        }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn depth(&self) -> usize {
        self.blocks.len()
    }

    pub fn patch(&self) -> usize {
        self.patch
    }

    /// The position embedding for a `grid_h`×`grid_w` patch grid, `[1, 1 + grid_h·grid_w, C]` (row 0 belongs
    /// to the class token). Unchanged at the native square grid; otherwise bicubic with scale factors
    /// `((grid + offset) / native)`, exactly as DINOv2's `interpolate_pos_encoding`.
    pub fn interpolated_pos_embed(&self, grid_h: usize, grid_w: usize) -> Tensor<3> {
        let pos = self.pos_embed.val();
        let native = self.native_grid;
        if grid_h * grid_w == native * native && grid_h == grid_w {
            return pos;
        }
        let c = self.dim;
        let class_pos = pos.clone().slice_dim(1, 0..1);
        let grid = pos
            .slice_dim(1, 1..native * native + 1)
            .reshape([1, native, native, c])
            .permute([0, 3, 1, 2]);
        let scale_h = (grid_h as f64 + self.interpolate_offset) / native as f64;
        let scale_w = (grid_w as f64 + self.interpolate_offset) / native as f64;
        let resized = bicubic_scale_factor(grid, scale_h, scale_w);
        let patches = resized
            .permute([0, 2, 3, 1])
            .reshape([1, grid_h * grid_w, c]);
        Tensor::cat(vec![class_pos, patches], 1)
    }

    /// Patch embedding + class token + position embedding: `[B, 1 + N, C]`.
    pub fn prepare_tokens(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, _, h, w] = x.dims();
        let (gh, gw) = (h / self.patch, w / self.patch);
        let patches = self
            .patch_embed
            .forward(x)
            .reshape([b, self.dim, gh * gw])
            .swap_dims(1, 2);
        let cls = self.cls_token.val().expand([b, 1, self.dim]);
        Tensor::cat(vec![cls, patches], 1) + self.interpolated_pos_embed(gh, gw)
    }

    /// The outputs of blocks `taps` (0-based, ascending), each after the final norm, split into patch and
    /// class tokens (`get_intermediate_layers(x, taps, return_class_token=True, norm=True)`).
    pub fn intermediate_layers(&self, x: Tensor<4>, taps: &[usize]) -> Vec<LayerTokens> {
        let mut tokens = self.prepare_tokens(x);
        let last = taps.iter().copied().max().unwrap_or(0);
        let mut out = Vec::with_capacity(taps.len());
        for (i, block) in self.blocks.iter().enumerate().take(last + 1) {
            tokens = block.forward(tokens);
            if taps.contains(&i) {
                let normed = self.norm.forward(tokens.clone());
                let [b, n, c] = normed.dims();
                out.push(LayerTokens {
                    class: normed.clone().slice_dim(1, 0..1).reshape([b, c]),
                    patches: normed.slice_dim(1, 1..n),
                });
            }
        }
        out
    }
}
