//! SAM's image encoder (`ImageEncoderViT`): 16-px patches, an absolute position embedding, pre-norm blocks
//! with windowed attention (zero-padded to a multiple of the window) or global attention, decomposed relative
//! positions on both, exact-GELU MLP, LayerNorm eps 1e-6, and the neck (1×1 conv, LayerNorm2d, 3×3 conv,
//! LayerNorm2d). Keys follow `sam_vit_b_01ec64.pth` under `image_encoder.`.
//!
//! # Shapes
//! - input `[B, 3, S, S]` (normalised and zero-padded as `Sam.preprocess`, S = `img_size`)
//! - output `[B, out_chans, S/16, S/16]`

use std::ops::Range;

use burn::module::Param;
use burn::prelude::*;
use deltavla_kernels::dense::Then;

use crate::layers::{
    attention_in_query_blocks, Conv2d, ConvShape, LayerNorm, LayerNorm2d, Linear, QUERY_BLOCK,
};
use crate::weights::{key, Checkpoint, WeightError, WeightSource};

#[derive(Debug, Clone, PartialEq)]
pub struct SamVitConfig {
    pub img_size: usize,
    pub patch: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
    pub out_chans: usize,
    pub window: usize,
    /// Blocks with global attention; the others attend within windows.
    pub global_blocks: Vec<usize>,
}

impl SamVitConfig {
    fn official(dim: usize, depth: usize, heads: usize, global_blocks: Vec<usize>) -> SamVitConfig {
        SamVitConfig {
            img_size: 1024,
            patch: 16,
            dim,
            depth,
            heads,
            mlp_ratio: 4.0,
            out_chans: 256,
            window: 14,
            global_blocks,
        }
    }

    pub fn vit_b() -> SamVitConfig {
        SamVitConfig::official(768, 12, 12, vec![2, 5, 8, 11])
    }

    pub fn vit_l() -> SamVitConfig {
        SamVitConfig::official(1024, 24, 16, vec![5, 11, 17, 23])
    }

    pub fn vit_h() -> SamVitConfig {
        SamVitConfig::official(1280, 32, 16, vec![7, 15, 23, 31])
    }

    fn grid(&self) -> usize {
        self.img_size / self.patch
    }
}

const EPS: f64 = 1e-6;

#[derive(Module, Debug)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    rel_pos_h: Param<Tensor<2>>,
    rel_pos_w: Param<Tensor<2>>,
    heads: usize,
}

/// `get_rel_pos` for equal query and key sizes: `rel_pos[q − k + size − 1]`, `[size, size, C]`.
fn relative_table(rel_pos: Tensor<2>, size: usize) -> Tensor<3> {
    let [_, c] = rel_pos.dims();
    let index: Vec<i64> = (0..size)
        .flat_map(|q| (0..size).map(move |k| (q + size - 1 - k) as i64))
        .collect();
    let index =
        Tensor::<1, Int>::from_data(TensorData::new(index, [size * size]), &rel_pos.device());
    rel_pos.select(0, index).reshape([size, size, c])
}

impl Attention {
    /// `[N, H, W, C]` → `[N, H, W, C]`, attention over all H·W positions of each of the N maps.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [n, h, w, c] = x.dims();
        let heads = self.heads;
        let hd = c / heads;
        let qkv = self
            .qkv
            .forward(x)
            .reshape([n, h * w, 3, heads, hd])
            .permute([2, 0, 3, 1, 4])
            .reshape([3, n * heads, h * w, hd]);
        let q: Tensor<3> = qkv
            .clone()
            .slice_dim(0, 0..1)
            .reshape([n * heads, h * w, hd]);
        let k: Tensor<3> = qkv
            .clone()
            .slice_dim(0, 1..2)
            .reshape([n * heads, h * w, hd]);
        let v: Tensor<3> = qkv.slice_dim(0, 2..3).reshape([n * heads, h * w, hd]);
        let scale = (hd as f64).powf(-0.5);
        // Decomposed relative positions use the unscaled queries.
        let bn = n * heads;
        let q_scaled = q.clone().mul_scalar(scale);
        let rq = q.reshape([bn, h, w, hd]);
        let table_h = relative_table(self.rel_pos_h.val(), h); // [h, kh, hd]
        let table_w = relative_table(self.rel_pos_w.val(), w); // [w, kw, hd]
        let rel_h = rq
            .clone()
            .permute([1, 0, 2, 3])
            .reshape([h, bn * w, hd])
            .matmul(table_h.swap_dims(1, 2))
            .reshape([h, bn, w, h])
            .permute([1, 0, 2, 3]); // [bn, qh, qw, kh]
        let rel_w = rq
            .permute([2, 0, 1, 3])
            .reshape([w, bn * h, hd])
            .matmul(table_w.swap_dims(1, 2))
            .reshape([w, bn, h, w])
            .permute([1, 2, 0, 3]); // [bn, qh, qw, kw]

        // Whole rows of the map per block, about QUERY_BLOCK positions: the [bn, h·w, h·w] scores of a
        // global block at 1024² are 800 MB at once.
        let rows = (QUERY_BLOCK / w).clamp(1, h);
        let biased = |scores: Tensor<3>, queries: Range<usize>| {
            let (top, end) = (queries.start / w, queries.end / w);
            let span = end - top;
            (scores.reshape([bn, span, w, h, w])
                + rel_h.clone().slice_dim(1, top..end).unsqueeze_dim::<5>(4)
                + rel_w.clone().slice_dim(1, top..end).unsqueeze_dim::<5>(3))
            .reshape([bn, span * w, h * w])
        };
        let out = attention_in_query_blocks(q_scaled, k.swap_dims(1, 2), v, rows * w, biased)
            .reshape([n, heads, h, w, hd])
            .permute([0, 2, 3, 1, 4])
            .reshape([n, h, w, c]);
        self.proj.forward(out)
    }
}

#[derive(Module, Debug)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    lin1: Linear,
    lin2: Linear,
    /// 0 = global attention.
    window: usize,
}

/// Zero-pads `[B, H, W, C]` to multiples of `window` and cuts it into `[B·nH·nW, window, window, C]`.
fn window_partition(x: Tensor<4>, window: usize) -> (Tensor<4>, usize, usize) {
    let [b, h, w, c] = x.dims();
    let (ph, pw) = (h.div_ceil(window) * window, w.div_ceil(window) * window);
    let device = x.device();
    let mut x = x;
    if pw > w {
        x = Tensor::cat(vec![x, Tensor::zeros([b, h, pw - w, c], &device)], 2);
    }
    if ph > h {
        x = Tensor::cat(vec![x, Tensor::zeros([b, ph - h, pw, c], &device)], 1);
    }
    let windows = x
        .reshape([b, ph / window, window, pw / window, window, c])
        .permute([0, 1, 3, 2, 4, 5])
        .reshape([b * (ph / window) * (pw / window), window, window, c]);
    (windows, ph, pw)
}

/// The inverse of [`window_partition`], dropping the padding.
fn window_unpartition(
    windows: Tensor<4>,
    window: usize,
    padded: (usize, usize),
    size: (usize, usize),
) -> Tensor<4> {
    let (ph, pw) = padded;
    let [n, _, _, c] = windows.dims();
    let b = n / ((ph / window) * (pw / window));
    let x = windows
        .reshape([b, ph / window, pw / window, window, window, c])
        .permute([0, 1, 3, 2, 4, 5])
        .reshape([b, ph, pw, c]);
    x.slice([0..b, 0..size.0, 0..size.1, 0..c])
}

impl Block {
    fn load(ws: &mut WeightSource, prefix: &str, cfg: &SamVitConfig, window: usize) -> Block {
        let c = cfg.dim;
        let hidden = (c as f64 * cfg.mlp_ratio) as usize;
        let span = if window > 0 { window } else { cfg.grid() };
        let hd = c / cfg.heads;
        Block {
            norm1: LayerNorm::load(ws, &key(prefix, "norm1"), c, EPS),
            attn: Attention {
                rel_pos_h: ws.param(&key(prefix, "attn.rel_pos_h"), [2 * span - 1, hd]),
                rel_pos_w: ws.param(&key(prefix, "attn.rel_pos_w"), [2 * span - 1, hd]),
                qkv: Linear::load(ws, &key(prefix, "attn.qkv"), c, 3 * c, true),
                proj: Linear::load(ws, &key(prefix, "attn.proj"), c, c, true),
                heads: cfg.heads,
            },
            norm2: LayerNorm::load(ws, &key(prefix, "norm2"), c, EPS),
            lin1: Linear::load(ws, &key(prefix, "mlp.lin1"), c, hidden, true),
            lin2: Linear::load(ws, &key(prefix, "mlp.lin2"), hidden, c, true),
            window,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, h, w, _] = x.dims();
        let normed = self.norm1.forward(x.clone());
        let attended = if self.window > 0 {
            let (windows, ph, pw) = window_partition(normed, self.window);
            window_unpartition(self.attn.forward(windows), self.window, (ph, pw), (h, w))
        } else {
            self.attn.forward(normed)
        };
        let x = x + attended;
        let hidden = self
            .lin1
            .forward_then(self.norm2.forward(x.clone()), Then::gelu());
        self.lin2.forward_then(hidden, Then::plus(x))
    }
}

/// Intermediate tensors the parity tests compare.
#[derive(Debug, Clone)]
pub struct SamVitTrace {
    /// Each block's output, `[B, H, W, C]`.
    pub blocks: Vec<Tensor<4>>,
    pub embedding: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct SamVit {
    patch_embed: Conv2d,
    pos_embed: Param<Tensor<4>>,
    blocks: Vec<Block>,
    neck_conv1: Conv2d,
    neck_norm1: LayerNorm2d,
    neck_conv2: Conv2d,
    neck_norm2: LayerNorm2d,
    out_chans: usize,
}

impl SamVit {
    /// Channels of the output embedding.
    pub fn out_chans(&self) -> usize {
        self.out_chans
    }

    /// Builds the encoder from the tensors under `prefix` (`image_encoder` in SAM checkpoints).
    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &SamVitConfig) -> SamVit {
        let (c, g, o) = (cfg.dim, cfg.grid(), cfg.out_chans);
        SamVit {
            pos_embed: ws.param(&key(prefix, "pos_embed"), [1, g, g, c]),
            patch_embed: Conv2d::patch_embedding(ws, prefix, c, cfg.patch),
            blocks: (0..cfg.depth)
                .map(|i| {
                    let window = if cfg.global_blocks.contains(&i) {
                        0
                    } else {
                        cfg.window
                    };
                    Block::load(ws, &key(prefix, &format!("blocks.{i}")), cfg, window)
                })
                .collect(),
            neck_conv1: Conv2d::load(
                ws,
                &key(prefix, "neck.0"),
                ConvShape::same(c, o, 1).no_bias(),
            ),
            neck_norm1: LayerNorm2d::load(ws, &key(prefix, "neck.1"), o, EPS),
            neck_conv2: Conv2d::load(
                ws,
                &key(prefix, "neck.2"),
                ConvShape::same(o, o, 3).no_bias(),
            ),
            neck_norm2: LayerNorm2d::load(ws, &key(prefix, "neck.3"), o, EPS),
            out_chans: o,
        }
    }

    /// Loads the image encoder of a SAM checkpoint strictly; the prompt encoder and mask decoder keys are
    /// ignored on purpose, anything else left over is an error.
    pub fn from_checkpoint(
        checkpoint: &Checkpoint,
        cfg: &SamVitConfig,
        device: &Device,
    ) -> Result<SamVit, WeightError> {
        let mut ws = WeightSource::new(checkpoint, device);
        let model = SamVit::load(&mut ws, "image_encoder", cfg);
        ws.finish(|k| k.starts_with("prompt_encoder.") || k.starts_with("mask_decoder."))?;
        Ok(model)
    }

    /// The keys and shapes `cfg` needs, without weights.
    pub fn expected_keys(cfg: &SamVitConfig, device: &Device) -> Vec<(String, Vec<usize>)> {
        let mut ws = WeightSource::probe(device);
        let _ = SamVit::load(&mut ws, "image_encoder", cfg);
        ws.requested().to_vec()
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.trace(x).embedding
    }

    pub fn trace(&self, x: Tensor<4>) -> SamVitTrace {
        let mut tokens = self.patch_embed.forward(x).permute([0, 2, 3, 1]) + self.pos_embed.val();
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for block in &self.blocks {
            tokens = block.forward(tokens);
            blocks.push(tokens.clone());
        }
        let x = tokens.permute([0, 3, 1, 2]);
        let x = self.neck_norm1.forward(self.neck_conv1.forward(x));
        let embedding = self.neck_norm2.forward(self.neck_conv2.forward(x));
        SamVitTrace { blocks, embedding }
    }
}
