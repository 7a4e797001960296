//! MobileSAM's TinyViT image encoder: a conv patch embedding (two stride-2 3×3 Conv+BN, GELU between), an
//! MBConv stage, then windowed-attention stages (attention with learned per-offset bias tables, a depthwise
//! "local" Conv+BN between attention and MLP), patch merging between stages (stride 1 into the 320/448/576-wide
//! stage), and SAM's neck. BatchNorm runs as in inference (running statistics, eps 1e-5); GELU is exact; the
//! LayerNorms use PyTorch's default eps 1e-5 (the neck's LayerNorm2d 1e-6). Keys follow `mobile_sam.pt` under
//! `image_encoder.`; the 1000-class head (`norm_head`, `head`) is not part of the encoder.
//!
//! # Shapes
//! - input `[B, 3, S, S]` (SAM-normalised, zero-padded) → `[B, neck, S/16, S/16]`

use burn::module::Param;
use burn::prelude::*;
use deltavla_kernels::dense::Then;
use deltavla_kernels::qkv_attention::{qkv_attention, QkvLayout};

use crate::layers::{Conv2d, ConvShape, LayerNorm, LayerNorm2d, Linear};
use crate::weights::{key, Checkpoint, WeightError, WeightSource};

#[derive(Debug, Clone, PartialEq)]
pub struct TinyVitConfig {
    pub img_size: usize,
    pub embed_dims: [usize; 4],
    pub depths: [usize; 4],
    pub num_heads: [usize; 4],
    pub window_sizes: [usize; 4],
    pub mlp_ratio: f64,
    pub mbconv_expand_ratio: f64,
    pub local_conv_size: usize,
    pub neck: usize,
}

impl TinyVitConfig {
    /// MobileSAM's `build_sam_vit_t`.
    pub fn mobile_sam() -> TinyVitConfig {
        TinyVitConfig {
            img_size: 1024,
            embed_dims: [64, 128, 160, 320],
            depths: [2, 2, 6, 2],
            num_heads: [2, 4, 5, 10],
            window_sizes: [7, 7, 14, 7],
            mlp_ratio: 4.0,
            mbconv_expand_ratio: 4.0,
            local_conv_size: 3,
            neck: 256,
        }
    }
}

const BN_EPS: f64 = 1e-5;
const LN_EPS: f64 = 1e-5;
const NECK_EPS: f64 = 1e-6;

/// `Conv2d_BN` under `prefix`: a bias-free convolution and an inference-mode BatchNorm, folded into one
/// convolution at load (`w · γ/√(σ² + ε)`, bias `β − μ · γ/√(σ² + ε)`): the four per-channel passes over
/// every output ran on one core and took 6 % of a 2-thread frame.
fn conv_bn(ws: &mut WeightSource, prefix: &str, shape: ConvShape) -> Conv2d {
    let o = shape.outputs;
    let bn = |name: &str| key(prefix, &format!("bn.{name}"));
    let conv = Conv2d::load(ws, &key(prefix, "c"), shape.no_bias());
    let weight: Tensor<1> = ws.tensor(&bn("weight"), [o]);
    let bias: Tensor<1> = ws.tensor(&bn("bias"), [o]);
    let mean: Tensor<1> = ws.tensor(&bn("running_mean"), [o]);
    let var: Tensor<1> = ws.tensor(&bn("running_var"), [o]);
    ws.unused(&bn("num_batches_tracked"), &[]);
    let scale = weight / (var + BN_EPS).sqrt();
    let shift = bias - mean * scale.clone();
    conv.with_channel_affine(scale, shift)
}

#[derive(Module, Debug)]
struct MbConv {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
}

impl MbConv {
    fn load(ws: &mut WeightSource, prefix: &str, dim: usize, expand: f64) -> MbConv {
        let hidden = (dim as f64 * expand) as usize;
        MbConv {
            conv1: conv_bn(ws, &key(prefix, "conv1"), ConvShape::same(dim, hidden, 1)),
            conv2: conv_bn(
                ws,
                &key(prefix, "conv2"),
                ConvShape::same(hidden, hidden, 3).groups(hidden),
            ),
            conv3: conv_bn(ws, &key(prefix, "conv3"), ConvShape::same(hidden, dim, 1)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.conv1.forward_then(x.clone(), Then::gelu());
        let y = self.conv2.forward_then(y, Then::gelu());
        self.conv3.forward_then(y, Then::plus(x).then_gelu())
    }
}

/// `PatchMerging`: 1×1, depthwise 3×3 (stride 2, or 1 into a 320/448/576-wide stage), 1×1; `[B, C, H, W]`
/// in, tokens `[B, L, C']` out.
#[derive(Module, Debug)]
struct PatchMerging {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
}

impl PatchMerging {
    fn load(ws: &mut WeightSource, prefix: &str, dim: usize, out: usize) -> PatchMerging {
        let stride = if matches!(out, 320 | 448 | 576) { 1 } else { 2 };
        PatchMerging {
            conv1: conv_bn(ws, &key(prefix, "conv1"), ConvShape::same(dim, out, 1)),
            conv2: conv_bn(
                ws,
                &key(prefix, "conv2"),
                ConvShape::same(out, out, 3).stride(stride).groups(out),
            ),
            conv3: conv_bn(ws, &key(prefix, "conv3"), ConvShape::same(out, out, 1)),
        }
    }

    /// Returns the tokens and the merged grid's height and width.
    fn forward(&self, x: Tensor<4>) -> (Tensor<3>, usize, usize) {
        let y = self.conv1.forward_then(x, Then::gelu());
        let y = self.conv2.forward_then(y, Then::gelu());
        let y = self.conv3.forward(y);
        let [b, c, h, w] = y.dims();
        (y.reshape([b, c, h * w]).swap_dims(1, 2), h, w)
    }
}

/// The offset table of a `window`×`window` attention: for each (query, key) position pair the index of
/// their (|Δy|, |Δx|) offset in order of first appearance, as TinyViT builds `attention_bias_idxs`.
fn offset_indices(window: usize) -> (Vec<i64>, usize) {
    let points: Vec<(usize, usize)> = (0..window)
        .flat_map(|y| (0..window).map(move |x| (y, x)))
        .collect();
    let mut offsets: Vec<(usize, usize)> = Vec::new();
    let mut indices = Vec::with_capacity(points.len() * points.len());
    for p in &points {
        for q in &points {
            let offset = (p.0.abs_diff(q.0), p.1.abs_diff(q.1));
            let index = match offsets.iter().position(|o| *o == offset) {
                Some(i) => i,
                None => {
                    offsets.push(offset);
                    offsets.len() - 1
                }
            };
            indices.push(index as i64);
        }
    }
    (indices, offsets.len())
}

#[derive(Module, Debug)]
struct Attention {
    norm: LayerNorm,
    qkv: Linear,
    proj: Linear,
    attention_biases: Param<Tensor<2>>,
    bias_index: Tensor<1, Int>,
    heads: usize,
    window: usize,
}

impl Attention {
    fn load(
        ws: &mut WeightSource,
        prefix: &str,
        dim: usize,
        heads: usize,
        window: usize,
    ) -> Attention {
        let (indices, offsets) = offset_indices(window);
        let n = indices.len();
        Attention {
            norm: LayerNorm::load(ws, &key(prefix, "norm"), dim, LN_EPS),
            qkv: Linear::load(ws, &key(prefix, "qkv"), dim, 3 * dim, true),
            proj: Linear::load(ws, &key(prefix, "proj"), dim, dim, true),
            attention_biases: ws.param(&key(prefix, "attention_biases"), [heads, offsets]),
            bias_index: Tensor::from_data(TensorData::new(indices, [n]), ws.device()),
            heads,
            window,
        }
    }

    /// `x` plus the attention of its windows' tokens `[N, window², C]` (the block's residual, added in
    /// the output projection).
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [_, n, _] = x.dims();
        let h = self.heads;
        let qkv = self.qkv.forward(self.norm.forward(x.clone()));
        let bias = self
            .attention_biases
            .val()
            .select(1, self.bias_index.clone())
            .reshape([h, n, n]);
        // Per head the projection holds [q | k | v] side by side (key_dim = head dim, attn_ratio 1).
        let out = qkv_attention(qkv, h, QkvLayout::HeadsThenParts, Some(bias));
        self.proj.forward_then(out, Then::plus(x))
    }
}

#[derive(Module, Debug)]
struct TinyVitBlock {
    attn: Attention,
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    local_conv: Conv2d,
    window: usize,
}

impl TinyVitBlock {
    fn load(
        ws: &mut WeightSource,
        prefix: &str,
        cfg: &TinyVitConfig,
        stage: usize,
    ) -> TinyVitBlock {
        let dim = cfg.embed_dims[stage];
        let hidden = (dim as f64 * cfg.mlp_ratio) as usize;
        let window = cfg.window_sizes[stage];
        TinyVitBlock {
            attn: Attention::load(ws, &key(prefix, "attn"), dim, cfg.num_heads[stage], window),
            norm: LayerNorm::load(ws, &key(prefix, "mlp.norm"), dim, LN_EPS),
            fc1: Linear::load(ws, &key(prefix, "mlp.fc1"), dim, hidden, true),
            fc2: Linear::load(ws, &key(prefix, "mlp.fc2"), hidden, dim, true),
            local_conv: conv_bn(
                ws,
                &key(prefix, "local_conv"),
                ConvShape::same(dim, dim, cfg.local_conv_size).groups(dim),
            ),
            window,
        }
    }

    /// Tokens `[B, H·W, C]` of an `h`×`w` map.
    fn forward(&self, x: Tensor<3>, h: usize, w: usize) -> Tensor<3> {
        let [b, l, c] = x.dims();
        let ws = self.window;
        // The residual rides through the windows with the tokens: the padding's zeros are cut off again.
        let x = if h == ws && w == ws {
            self.attn.forward(x)
        } else {
            let (ph, pw) = (h.div_ceil(ws) * ws, w.div_ceil(ws) * ws);
            let device = x.device();
            let mut grid = x.reshape([b, h, w, c]);
            if pw > w {
                grid = Tensor::cat(vec![grid, Tensor::zeros([b, h, pw - w, c], &device)], 2);
            }
            if ph > h {
                grid = Tensor::cat(vec![grid, Tensor::zeros([b, ph - h, pw, c], &device)], 1);
            }
            let (nh, nw) = (ph / ws, pw / ws);
            let windows = grid
                .reshape([b, nh, ws, nw, ws, c])
                .swap_dims(2, 3)
                .reshape([b * nh * nw, ws * ws, c]);
            self.attn
                .forward(windows)
                .reshape([b, nh, nw, ws, ws, c])
                .swap_dims(2, 3)
                .reshape([b, ph, pw, c])
                .slice([0..b, 0..h, 0..w, 0..c])
                .reshape([b, l, c])
        };
        // The tokens are already the channels-last map the depthwise local convolution reads.
        let x = self
            .local_conv
            .forward_channels_last(x.reshape([b, h, w, c]), Then::nothing())
            .reshape([b, l, c]);
        let hidden = self
            .fc1
            .forward_then(self.norm.forward(x.clone()), Then::gelu());
        self.fc2.forward_then(hidden, Then::plus(x))
    }
}

/// Intermediate tensors the parity tests compare.
#[derive(Debug, Clone)]
pub struct TinyVitTrace {
    pub patch_embed: Tensor<4>,
    /// Each stage's output (after its patch merging), tokens `[B, L, C]`.
    pub layers: Vec<Tensor<3>>,
    pub embedding: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct TinyVit {
    patch_embed1: Conv2d,
    patch_embed2: Conv2d,
    mbconv: Vec<MbConv>,
    stages: Vec<Vec<TinyVitBlock>>,
    merges: Vec<PatchMerging>,
    neck_conv1: Conv2d,
    neck_norm1: LayerNorm2d,
    neck_conv2: Conv2d,
    neck_norm2: LayerNorm2d,
    img_size: usize,
    neck: usize,
}

impl TinyVit {
    /// Channels of the output embedding.
    pub fn out_chans(&self) -> usize {
        self.neck
    }

    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &TinyVitConfig) -> TinyVit {
        let d = cfg.embed_dims;
        let p = |name: &str| key(prefix, name);
        let patch_embed1 = conv_bn(
            ws,
            &p("patch_embed.seq.0"),
            ConvShape::same(3, d[0] / 2, 3).stride(2),
        );
        let patch_embed2 = conv_bn(
            ws,
            &p("patch_embed.seq.2"),
            ConvShape::same(d[0] / 2, d[0], 3).stride(2),
        );
        let mbconv = (0..cfg.depths[0])
            .map(|i| {
                MbConv::load(
                    ws,
                    &p(&format!("layers.0.blocks.{i}")),
                    d[0],
                    cfg.mbconv_expand_ratio,
                )
            })
            .collect();
        let mut stages = Vec::new();
        let mut merges = Vec::new();
        for stage in 0..4 {
            if stage > 0 {
                stages.push(
                    (0..cfg.depths[stage])
                        .map(|i| {
                            TinyVitBlock::load(
                                ws,
                                &p(&format!("layers.{stage}.blocks.{i}")),
                                cfg,
                                stage,
                            )
                        })
                        .collect(),
                );
            }
            if stage < 3 {
                merges.push(PatchMerging::load(
                    ws,
                    &p(&format!("layers.{stage}.downsample")),
                    d[stage],
                    d[stage + 1],
                ));
            }
        }
        TinyVit {
            patch_embed1,
            patch_embed2,
            mbconv,
            stages,
            merges,
            neck_conv1: Conv2d::load(
                ws,
                &p("neck.0"),
                ConvShape::same(d[3], cfg.neck, 1).no_bias(),
            ),
            neck_norm1: LayerNorm2d::load(ws, &p("neck.1"), cfg.neck, NECK_EPS),
            neck_conv2: Conv2d::load(
                ws,
                &p("neck.2"),
                ConvShape::same(cfg.neck, cfg.neck, 3).no_bias(),
            ),
            neck_norm2: LayerNorm2d::load(ws, &p("neck.3"), cfg.neck, NECK_EPS),
            img_size: cfg.img_size,
            neck: cfg.neck,
        }
    }

    /// Loads the image encoder of a MobileSAM checkpoint strictly; prompt encoder, mask decoder and the
    /// classification head are ignored on purpose.
    pub fn from_checkpoint(
        checkpoint: &Checkpoint,
        cfg: &TinyVitConfig,
        device: &Device,
    ) -> Result<TinyVit, WeightError> {
        let mut ws = WeightSource::new(checkpoint, device);
        let model = TinyVit::load(&mut ws, "image_encoder", cfg);
        ws.finish(is_ignored)?;
        Ok(model)
    }

    pub fn expected_keys(cfg: &TinyVitConfig, device: &Device) -> Vec<(String, Vec<usize>)> {
        let mut ws = WeightSource::probe(device);
        let _ = TinyVit::load(&mut ws, "image_encoder", cfg);
        ws.requested().to_vec()
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.trace(x).embedding
    }

    pub fn trace(&self, x: Tensor<4>) -> TinyVitTrace {
        let patch_embed = self
            .patch_embed2
            .forward(self.patch_embed1.forward_then(x, Then::gelu()));
        let mut map = patch_embed.clone();
        for block in &self.mbconv {
            map = block.forward(map);
        }
        let [b, _, _, _] = map.dims();
        let (mut tokens, mut h, mut w) = self.merges[0].forward(map);
        let mut layers = vec![tokens.clone()];
        for (stage, blocks) in self.stages.iter().enumerate() {
            for block in blocks {
                tokens = block.forward(tokens, h, w);
            }
            if let Some(merge) = self.merges.get(stage + 1) {
                let [_, _, c] = tokens.dims();
                (tokens, h, w) = merge.forward(tokens.swap_dims(1, 2).reshape([b, c, h, w]));
            }
            layers.push(tokens.clone());
        }
        let grid = self.img_size / 16;
        let [_, _, c] = tokens.dims();
        let x = tokens.reshape([b, grid, grid, c]).permute([0, 3, 1, 2]);
        let x = self.neck_norm1.forward(self.neck_conv1.forward(x));
        let embedding = self.neck_norm2.forward(self.neck_conv2.forward(x));
        TinyVitTrace {
            patch_embed,
            layers,
            embedding,
        }
    }
}

/// Checkpoint keys outside the encoder.
pub fn is_ignored(key: &str) -> bool {
    [
        "prompt_encoder.",
        "mask_decoder.",
        "image_encoder.norm_head.",
        "image_encoder.head.",
    ]
    .iter()
    .any(|p| key.starts_with(p))
}
