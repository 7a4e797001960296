//! CoTracker3's update transformer (the reference's `EfficientUpdateFormer`): per track, attention over time;
//! then, every `time_depth / space_depth` time blocks, attention across tracks through a few learned virtual
//! tracks (virtual ← points, virtual ↔ virtual, points ← virtual); then heads for the coordinate update and
//! the visibility and confidence logits.
//!
//! Blocks use affine-free LayerNorms (eps 1e-6) and the tanh approximation of GELU; the context of a cross
//! attention goes through an affine LayerNorm (eps 1e-5). Attention heads are 48 wide in the official model;
//! here the width is the model width divided by the head count, as the reference's reshape computes it.
//!
//! # Shapes
//! - input `[B, N, T, input_dim]` → `[B, N, T, 4]`: (dx, dy, dvis, dconf)

use burn::module::Param;
use burn::prelude::*;
use deltavla_kernels::activation::softmax_last;

use crate::layers::{LayerNorm, Linear};
use crate::weights::{key, WeightSource};

/// The transformer's sizes.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateFormerConfig {
    pub input_dim: usize,
    pub hidden: usize,
    pub heads: usize,
    pub time_depth: usize,
    /// Cross-track blocks; 0 turns cross-track attention off.
    pub space_depth: usize,
    pub mlp_ratio: f64,
    pub virtual_tracks: usize,
}

const BLOCK_NORM_EPS: f64 = 1e-6;
const CONTEXT_NORM_EPS: f64 = 1e-5;

/// LayerNorm over the last axis without weights (biased variance).
fn plain_layer_norm(x: Tensor<3>, eps: f64) -> Tensor<3> {
    let mean = x.clone().mean_dim(2);
    let centred = x - mean;
    let var = centred.clone().powi_scalar(2).mean_dim(2);
    centred / (var + eps).sqrt()
}

/// `nn.GELU(approximate="tanh")`: `x/2 · (1 + tanh(√(2/π) · (x + 0.044715 x³)))`.
fn gelu_tanh(x: Tensor<3>) -> Tensor<3> {
    // x·x·x, not powi(3): the CPU backend computes integer powers above 2 with powf.
    let cube = x.clone() * x.clone() * x.clone();
    let inner =
        (x.clone() + cube.mul_scalar(0.044715)).mul_scalar((2.0 / std::f64::consts::PI).sqrt());
    x.clone().mul_scalar(0.5) * (inner.tanh() + 1.0)
}

#[derive(Module, Debug)]
struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn load(ws: &mut WeightSource, prefix: &str, dim: usize, hidden: usize) -> Mlp {
        Mlp {
            fc1: Linear::load(ws, &key(prefix, "fc1"), dim, hidden, true),
            fc2: Linear::load(ws, &key(prefix, "fc2"), hidden, dim, true),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(gelu_tanh(self.fc1.forward(x)))
    }
}

/// Multi-head attention of `x` over `context` (itself for self-attention).
#[derive(Module, Debug)]
struct Attention {
    to_q: Linear,
    to_kv: Linear,
    to_out: Linear,
    heads: usize,
}

impl Attention {
    fn load(ws: &mut WeightSource, prefix: &str, dim: usize, heads: usize) -> Attention {
        Attention {
            to_q: Linear::load(ws, &key(prefix, "to_q"), dim, dim, true),
            to_kv: Linear::load(ws, &key(prefix, "to_kv"), dim, 2 * dim, true),
            to_out: Linear::load(ws, &key(prefix, "to_out"), dim, dim, true),
            heads,
        }
    }

    fn forward(&self, x: Tensor<3>, context: Tensor<3>) -> Tensor<3> {
        let [b, n1, c] = x.dims();
        let n2 = context.dims()[1];
        let (h, d) = (self.heads, c / self.heads);
        let q = self.to_q.forward(x).reshape([b, n1, h, d]).swap_dims(1, 2);
        let kv = self.to_kv.forward(context);
        let k = kv
            .clone()
            .slice_dim(2, 0..c)
            .reshape([b, n2, h, d])
            .swap_dims(1, 2);
        let v = kv
            .slice_dim(2, c..2 * c)
            .reshape([b, n2, h, d])
            .swap_dims(1, 2);
        let similarity = q
            .matmul(k.swap_dims(2, 3))
            .mul_scalar((d as f64).powf(-0.5));
        let out = softmax_last(similarity)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([b, n1, c]);
        self.to_out.forward(out)
    }
}

/// Self-attention block: `x + attn(norm(x))`, then `x + mlp(norm(x))`.
#[derive(Module, Debug)]
struct AttnBlock {
    attn: Attention,
    mlp: Mlp,
}

impl AttnBlock {
    fn load(ws: &mut WeightSource, prefix: &str, cfg: &UpdateFormerConfig) -> AttnBlock {
        AttnBlock {
            attn: Attention::load(ws, &key(prefix, "attn"), cfg.hidden, cfg.heads),
            mlp: Mlp::load(ws, &key(prefix, "mlp"), cfg.hidden, cfg.mlp_hidden()),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let normed = plain_layer_norm(x.clone(), BLOCK_NORM_EPS);
        let x = x + self.attn.forward(normed.clone(), normed);
        let normed = plain_layer_norm(x.clone(), BLOCK_NORM_EPS);
        x + self.mlp.forward(normed)
    }
}

/// Cross-attention block: `x + attn(norm(x), norm_context(context))`, then `x + mlp(norm(x))`.
#[derive(Module, Debug)]
struct CrossAttnBlock {
    norm_context: LayerNorm,
    cross_attn: Attention,
    mlp: Mlp,
}

impl CrossAttnBlock {
    fn load(ws: &mut WeightSource, prefix: &str, cfg: &UpdateFormerConfig) -> CrossAttnBlock {
        CrossAttnBlock {
            norm_context: LayerNorm::load(
                ws,
                &key(prefix, "norm_context"),
                cfg.hidden,
                CONTEXT_NORM_EPS,
            ),
            cross_attn: Attention::load(ws, &key(prefix, "cross_attn"), cfg.hidden, cfg.heads),
            mlp: Mlp::load(ws, &key(prefix, "mlp"), cfg.hidden, cfg.mlp_hidden()),
        }
    }

    fn forward(&self, x: Tensor<3>, context: Tensor<3>) -> Tensor<3> {
        let normed = plain_layer_norm(x.clone(), BLOCK_NORM_EPS);
        let x = x + self
            .cross_attn
            .forward(normed, self.norm_context.forward(context));
        let normed = plain_layer_norm(x.clone(), BLOCK_NORM_EPS);
        x + self.mlp.forward(normed)
    }
}

impl UpdateFormerConfig {
    fn mlp_hidden(&self) -> usize {
        (self.hidden as f64 * self.mlp_ratio) as usize
    }
}

#[derive(Module, Debug)]
pub struct UpdateFormer {
    input_transform: Linear,
    flow_head: Linear,
    vis_conf_head: Linear,
    /// `[1, V, 1, hidden]` (the checkpoint's key is spelled `virual_tracks`).
    virtual_tracks: Param<Tensor<4>>,
    time_blocks: Vec<AttnBlock>,
    space_virtual_blocks: Vec<AttnBlock>,
    space_point2virtual_blocks: Vec<CrossAttnBlock>,
    space_virtual2point_blocks: Vec<CrossAttnBlock>,
}

impl UpdateFormer {
    /// Builds the transformer from the tensors under `prefix` (`updateformer`).
    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &UpdateFormerConfig) -> UpdateFormer {
        let h = cfg.hidden;
        let blocks = |ws: &mut WeightSource, name: &str, count: usize| -> Vec<AttnBlock> {
            (0..count)
                .map(|i| AttnBlock::load(ws, &key(prefix, &format!("{name}.{i}")), cfg))
                .collect()
        };
        let cross = |ws: &mut WeightSource, name: &str| -> Vec<CrossAttnBlock> {
            (0..cfg.space_depth)
                .map(|i| CrossAttnBlock::load(ws, &key(prefix, &format!("{name}.{i}")), cfg))
                .collect()
        };
        UpdateFormer {
            input_transform: Linear::load(
                ws,
                &key(prefix, "input_transform"),
                cfg.input_dim,
                h,
                true,
            ),
            flow_head: Linear::load(ws, &key(prefix, "flow_head"), h, 2, true),
            vis_conf_head: Linear::load(ws, &key(prefix, "vis_conf_head"), h, 2, true),
            virtual_tracks: ws.param(&key(prefix, "virual_tracks"), [1, cfg.virtual_tracks, 1, h]),
            time_blocks: blocks(ws, "time_blocks", cfg.time_depth),
            space_virtual_blocks: blocks(ws, "space_virtual_blocks", cfg.space_depth),
            space_point2virtual_blocks: cross(ws, "space_point2virtual_blocks"),
            space_virtual2point_blocks: cross(ws, "space_virtual2point_blocks"),
        }
    }

    /// `[B, N, T, input_dim]` → `[B, N, T, 4]`.
    pub fn forward(&self, input: Tensor<4>) -> Tensor<4> {
        let tokens = self.input_transform.forward(input);
        let [b, n, t, c] = tokens.dims();
        let v = self.virtual_tracks.val().dims()[1];
        let virtual_tokens = self.virtual_tracks.val().expand([b, v, t, c]);
        let mut tokens = Tensor::cat(vec![tokens, virtual_tokens], 1);
        let all = n + v;
        let space_every = self
            .time_blocks
            .len()
            .checked_div(self.space_virtual_blocks.len())
            .unwrap_or(0);
        let mut j = 0;
        for (i, block) in self.time_blocks.iter().enumerate() {
            tokens = block
                .forward(tokens.reshape([b * all, t, c]))
                .reshape([b, all, t, c]);
            if space_every > 0 && i % space_every == 0 && j < self.space_virtual_blocks.len() {
                let space = tokens.swap_dims(1, 2).reshape([b * t, all, c]);
                let points = space.clone().slice_dim(1, 0..n);
                let virtuals = space.slice_dim(1, n..all);
                let virtuals = self.space_virtual2point_blocks[j].forward(virtuals, points.clone());
                let virtuals = self.space_virtual_blocks[j].forward(virtuals);
                let points = self.space_point2virtual_blocks[j].forward(points, virtuals.clone());
                tokens = Tensor::cat(vec![points, virtuals], 1)
                    .reshape([b, t, all, c])
                    .swap_dims(1, 2);
                j += 1;
            }
        }
        let tokens = tokens.slice_dim(1, 0..n);
        Tensor::cat(
            vec![
                self.flow_head.forward(tokens.clone()),
                self.vis_conf_head.forward(tokens),
            ],
            3,
        )
    }
}
