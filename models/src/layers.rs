//! The few layers the label models are made of, built straight from checkpoint tensors in PyTorch's layouts
//! (so nothing is renamed or re-indexed on the way in) and computed the way PyTorch computes them.

use std::ops::Range;

use burn::module::Param;
use burn::prelude::*;
use burn::tensor::module::{conv_transpose2d, layer_norm};
use burn::tensor::ops::ConvTransposeOptions;
use burn::tensor::{DType, FloatDType};
use deltavla_kernels::activation::{gelu, softmax_last};
use deltavla_kernels::attention::{fused_masked_attention, AttentionLayout};
use deltavla_kernels::dense::{self, Then};

use crate::weights::{key, WeightSource};

/// `t` as `dtype` (itself when it already is).
pub(crate) fn as_float<const D: usize>(t: Tensor<D>, dtype: FloatDType) -> Tensor<D> {
    if t.dtype() == DType::from(dtype) {
        t
    } else {
        t.cast(dtype)
    }
}

/// The float dtype of a tensor known to be float.
pub(crate) fn float_dtype(dtype: DType) -> FloatDType {
    match dtype {
        DType::F16 => FloatDType::F16,
        DType::BF16 => FloatDType::BF16,
        DType::F64 => FloatDType::F64,
        _ => FloatDType::F32,
    }
}

/// `nn.Linear`: y = x Wᵀ + b. The weight is kept transposed (`[in, out]`) so the forward pass is one matmul.
/// A frozen layer may store its weight and bias in f16 ([`Linear::stored_as`]): the product then runs in
/// f16 (the input cast down, the result cast back), so neither the forward nor the backward pass holds an
/// f32 copy of the weight.
#[derive(Module, Debug)]
pub struct Linear {
    weight_t: Param<Tensor<2>>,
    bias: Option<Param<Tensor<1>>>,
}

impl Linear {
    pub fn load(
        ws: &mut WeightSource,
        prefix: &str,
        inputs: usize,
        outputs: usize,
        bias: bool,
    ) -> Linear {
        Linear {
            weight_t: Param::from_tensor(
                ws.matrix_transposed(&key(prefix, "weight"), [outputs, inputs]),
            ),
            bias: bias.then(|| ws.param(&key(prefix, "bias"), [outputs])),
        }
    }

    /// Wᵀ, `[in, out]`.
    pub fn weight_t(&self) -> Tensor<2> {
        self.weight_t.val()
    }

    /// A new layer (new, trainable f32 parameters) holding this one's current values.
    pub fn copied(&self) -> Linear {
        Linear {
            weight_t: Param::from_tensor(as_float(self.weight_t.val().detach(), FloatDType::F32)),
            bias: self
                .bias
                .as_ref()
                .map(|b| Param::from_tensor(as_float(b.val().detach(), FloatDType::F32))),
        }
    }

    /// The same layer with its weight and bias stored as `dtype` (for frozen layers: f16 halves their
    /// memory; values are rounded to nearest).
    pub fn stored_as(self, dtype: FloatDType) -> Linear {
        Linear {
            weight_t: self.weight_t.map(|w| as_float(w, dtype)),
            bias: self.bias.map(|b| b.map(|b| as_float(b, dtype))),
        }
    }

    /// The dtype the weight is stored in.
    pub fn stored_dtype(&self) -> DType {
        self.weight_t.val().dtype()
    }

    /// The same layer with its weight and bias excluded from gradients.
    pub fn frozen(self) -> Linear {
        Linear {
            weight_t: self.weight_t.set_require_grad(false),
            bias: self.bias.map(|b| b.set_require_grad(false)),
        }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.forward_then(x, Then::nothing())
    }

    /// The layer followed by `then` (a residual of the output's shape added, then the GELU) in the same
    /// op where the backend has one.
    pub fn forward_then<const D: usize>(&self, x: Tensor<D>, then: Then<D>) -> Tensor<D> {
        // One [rows, in] × [in, out] product over all leading axes: a broadcast batched matmul would run
        // one small product per leading index (784 products of 2 rows for CoTracker's time attention).
        let dims = x.dims();
        let weight = self.weight_t.val();
        let [inputs, outputs] = weight.dims();
        let rows = dims[..D - 1].iter().product::<usize>();
        let mut out_dims = dims;
        out_dims[D - 1] = outputs;
        let compute = float_dtype(x.dtype());
        let stored = float_dtype(weight.dtype());
        if compute == FloatDType::F32 && stored == FloatDType::F32 {
            // Burn's matmul and separate passes on other backends; on Flex one row-blocked product onto
            // the bias and residual, which uses every core.
            let bias = self.bias.as_ref().map(|b| b.val());
            let then = Then {
                scale: then.scale,
                residual: then.residual.map(|r| r.reshape([rows, outputs])),
                gelu: then.gelu,
            };
            return dense::linear(x.reshape([rows, inputs]), weight, bias, then).reshape(out_dims);
        }
        let y = as_float(x.reshape([rows, inputs]), stored).matmul(weight);
        let y = as_float(y, compute).reshape(out_dims);
        let y = match &self.bias {
            Some(b) => y + as_float(b.val(), compute).unsqueeze(),
            None => y,
        };
        apply_then(y, then, D - 1)
    }
}

/// `then` in Burn's own ops on `y`, whose channels are axis `channel_axis`: the scale, the residual,
/// the GELU.
fn apply_then<const D: usize>(y: Tensor<D>, then: Then<D>, channel_axis: usize) -> Tensor<D> {
    let y = match then.scale {
        Some(s) => {
            let mut shape = [1; D];
            shape[channel_axis] = s.dims()[0];
            let dtype = float_dtype(y.dtype());
            y * as_float(s, dtype).reshape(shape)
        }
        None => y,
    };
    let y = match then.residual {
        Some(r) => y + r,
        None => y,
    };
    if then.gelu {
        gelu(y)
    } else {
        y
    }
}

/// `nn.LayerNorm` over the last dimension (biased variance, as PyTorch).
#[derive(Module, Debug)]
pub struct LayerNorm {
    weight: Param<Tensor<1>>,
    bias: Param<Tensor<1>>,
    eps: f64,
}

impl LayerNorm {
    pub fn load(ws: &mut WeightSource, prefix: &str, dim: usize, eps: f64) -> LayerNorm {
        LayerNorm {
            weight: ws.param(&key(prefix, "weight"), [dim]),
            bias: ws.param(&key(prefix, "bias"), [dim]),
            eps,
        }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        // Burn's layer-norm op: one fused, row-parallel pass on Flex (the mean, centred variance, scale
        // and shift as separate ops were eight full passes over the activations), the same composition
        // as before on other backends and under Autodiff.
        let dtype = float_dtype(x.dtype());
        layer_norm(
            x,
            as_float(self.weight.val(), dtype),
            Some(as_float(self.bias.val(), dtype)),
            self.eps,
        )
    }
}

/// SAM's `LayerNorm2d`: normalises each position of `[B, C, H, W]` over its channels.
#[derive(Module, Debug)]
pub struct LayerNorm2d {
    weight: Param<Tensor<1>>,
    bias: Param<Tensor<1>>,
    eps: f64,
}

impl LayerNorm2d {
    pub fn load(ws: &mut WeightSource, prefix: &str, channels: usize, eps: f64) -> LayerNorm2d {
        LayerNorm2d {
            weight: ws.param(&key(prefix, "weight"), [channels]),
            bias: ws.param(&key(prefix, "bias"), [channels]),
            eps,
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, c, _, _] = x.dims();
        let mean = x.clone().mean_dim(1);
        let centred = x - mean;
        let var = centred.clone().powi_scalar(2).mean_dim(1);
        let normed = centred / (var + self.eps).sqrt();
        normed * self.weight.val().reshape([1, c, 1, 1]) + self.bias.val().reshape([1, c, 1, 1])
    }
}

/// `nn.Conv2d` (square kernel, symmetric padding, no dilation).
#[derive(Module, Debug)]
pub struct Conv2d {
    weight: Param<Tensor<4>>,
    bias: Option<Param<Tensor<1>>>,
    stride: usize,
    padding: usize,
    groups: usize,
}

/// The shape of a convolution: channels, kernel, stride, padding, groups, bias.
#[derive(Debug, Clone, Copy)]
pub struct ConvShape {
    pub inputs: usize,
    pub outputs: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub groups: usize,
    pub bias: bool,
}

impl ConvShape {
    /// A `kernel`×`kernel` convolution with bias, stride 1 and "same" padding.
    pub fn same(inputs: usize, outputs: usize, kernel: usize) -> ConvShape {
        ConvShape {
            inputs,
            outputs,
            kernel,
            stride: 1,
            padding: kernel / 2,
            groups: 1,
            bias: true,
        }
    }

    pub fn stride(self, stride: usize) -> ConvShape {
        ConvShape { stride, ..self }
    }

    pub fn padding(self, padding: usize) -> ConvShape {
        ConvShape { padding, ..self }
    }

    pub fn no_bias(self) -> ConvShape {
        ConvShape {
            bias: false,
            ..self
        }
    }

    pub fn groups(self, groups: usize) -> ConvShape {
        ConvShape { groups, ..self }
    }
}

impl Conv2d {
    pub fn load(ws: &mut WeightSource, prefix: &str, shape: ConvShape) -> Conv2d {
        let weight = ws.param(
            &key(prefix, "weight"),
            [
                shape.outputs,
                shape.inputs / shape.groups,
                shape.kernel,
                shape.kernel,
            ],
        );
        Conv2d {
            weight,
            bias: shape
                .bias
                .then(|| ws.param(&key(prefix, "bias"), [shape.outputs])),
            stride: shape.stride,
            padding: shape.padding,
            groups: shape.groups,
        }
    }

    /// This convolution followed by `y · scale + shift` per output channel, as one convolution (an
    /// inference-mode BatchNorm folded in: the weights scaled, the bias `bias · scale + shift`).
    pub fn with_channel_affine(self, scale: Tensor<1>, shift: Tensor<1>) -> Conv2d {
        let [outputs, _, _, _] = self.weight.val().dims();
        let bias = match &self.bias {
            Some(b) => b.val() * scale.clone() + shift,
            None => shift,
        };
        Conv2d {
            weight: Param::from_tensor(self.weight.val() * scale.reshape([outputs, 1, 1, 1])),
            bias: Some(Param::from_tensor(bias)),
            ..self
        }
    }

    /// A ViT's patch embedding (`patch_embed.proj` under `prefix`): a `patch`×`patch` convolution with
    /// stride `patch`, no padding, from RGB to `dim` channels.
    pub fn patch_embedding(
        ws: &mut WeightSource,
        prefix: &str,
        dim: usize,
        patch: usize,
    ) -> Conv2d {
        Conv2d::load(
            ws,
            &key(prefix, "patch_embed.proj"),
            ConvShape::same(3, dim, patch).stride(patch).padding(0),
        )
    }

    /// `[B, C_in, H, W]` → `[B, C_out, H', W']`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_then(x, Then::nothing())
    }

    /// The convolution followed by `then` (a residual of the output's shape added, then the GELU), in the
    /// same op for ungrouped convolutions.
    pub fn forward_then(&self, x: Tensor<4>, then: Then<4>) -> Tensor<4> {
        // Im2col blocks over gemm for ungrouped convolutions and a per-plane kernel for depthwise ones
        // on Flex (Flex's own strided 3×3 path ran at a third of PyTorch's speed, its grouped one
        // mostly on one core); Burn's conv2d elsewhere.
        let bias = self.bias.as_ref().map(|b| b.val());
        let geometry = (self.stride, self.padding, self.groups);
        dense::conv2d(x, self.weight.val(), bias, geometry, then)
    }

    /// The convolution of a channels-last map `[B, H, W, C_in]` (a ViT's tokens seen as a grid) into
    /// `[B, H', W', C_out]`, then `then` in that layout. Depthwise convolutions run as one op in that
    /// layout (no transpose to planes and back on Flex); others go through planes.
    pub fn forward_channels_last(&self, x: Tensor<4>, then: Then<4>) -> Tensor<4> {
        let [outputs, per_group, _, _] = self.weight.val().dims();
        let bias = self.bias.as_ref().map(|b| b.val());
        if per_group == 1 && self.groups == outputs {
            let geometry = (self.stride, self.padding);
            return dense::depthwise_conv2d_channels_last(
                x,
                self.weight.val(),
                bias,
                geometry,
                then,
            );
        }
        let planes = self.forward(x.permute([0, 3, 1, 2]));
        apply_then(planes.permute([0, 2, 3, 1]), then, 3)
    }
}

/// `nn.ConvTranspose2d` with kernel = stride and no padding (the DPT head's upsampling layers).
#[derive(Module, Debug)]
pub struct ConvTranspose2d {
    weight: Param<Tensor<4>>,
    bias: Param<Tensor<1>>,
    stride: usize,
}

impl ConvTranspose2d {
    pub fn load(
        ws: &mut WeightSource,
        prefix: &str,
        channels: usize,
        stride: usize,
    ) -> ConvTranspose2d {
        // PyTorch stores transposed-convolution weights as [C_in, C_out, k, k], as Burn does.
        ConvTranspose2d {
            weight: ws.param(&key(prefix, "weight"), [channels, channels, stride, stride]),
            bias: ws.param(&key(prefix, "bias"), [channels]),
            stride,
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        conv_transpose2d(
            x,
            self.weight.val(),
            Some(self.bias.val()),
            ConvTransposeOptions::new([self.stride; 2], [0, 0], [0, 0], [1, 1], 1),
        )
    }
}

/// Query positions per block of the host attention. Measured on Depth-Anything V2-S at 518² and 518×686
/// (1 and 2 threads, blocks of 16 to 512 rows): 128 to 256 were fastest, 20-30 % ahead of Burn's own
/// tiled attention on Flex, which was itself 10-15 % ahead of materialising all `[N, N]` scores at once.
pub const QUERY_BLOCK: usize = 128;

/// `softmax(biased(q kᵀ)) v` with the queries (axis `D - 2` of `q_scaled`, already scaled) taken `block`
/// at a time, so each block's scores stay in cache through the products and the softmax. `biased` gets a
/// block's scores and its query range (to add a bias; the identity for none).
pub fn attention_in_query_blocks<const D: usize>(
    q_scaled: Tensor<D>,
    k_t: Tensor<D>,
    v: Tensor<D>,
    block: usize,
    biased: impl Fn(Tensor<D>, Range<usize>) -> Tensor<D>,
) -> Tensor<D> {
    let queries = q_scaled.dims()[D - 2];
    let blocks: Vec<Tensor<D>> = (0..queries)
        .step_by(block.max(1))
        .map(|start| {
            let range = start..(start + block.max(1)).min(queries);
            let scores = q_scaled
                .clone()
                .slice_dim(D - 2, range.clone())
                .matmul(k_t.clone());
            softmax_last(biased(scores, range)).matmul(v.clone())
        })
        .collect();
    Tensor::cat(blocks, D - 2)
}

/// timm's (and DINOv2's) unmasked multi-head self-attention core: the fused `qkv` projection's output
/// `[B, N, 3C]` → `softmax(q kᵀ / sqrt(C/heads)) v`, heads merged back: `[B, N, C]` (before the output
/// projection). One op: on Flex a host kernel reading q, k and v in place, elsewhere Burn's attention.
pub fn qkv_self_attention(qkv: Tensor<3>, heads: usize) -> Tensor<3> {
    deltavla_kernels::qkv_attention::qkv_self_attention(qkv, heads)
}

/// The same attention restricted by a token-group layout, through the fused masked-attention op (whose
/// scale is the layout's, `1/sqrt(head_dim)`).
pub fn qkv_masked_attention(qkv: Tensor<3>, heads: usize, layout: &AttentionLayout) -> Tensor<3> {
    let [b, n, c3] = qkv.dims();
    let (q, k, v) = split_qkv(qkv, heads);
    match fused_masked_attention(q, k, v, layout) {
        Ok(out) => out.swap_dims(1, 2).reshape([b, n, c3 / 3]),
        // Callers build the layout for this very sequence and head size: a mismatch is a bug.
        Err(err) => panic!("masked ViT attention: {err}"),
    }
}

/// q, k, v `[B, heads, N, C/heads]` of a fused `[B, N, 3C]` projection (timm's layout: q, k, v blocks).
fn split_qkv(qkv: Tensor<3>, heads: usize) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
    let [b, n, c3] = qkv.dims();
    let hd = c3 / 3 / heads;
    let qkv = qkv.reshape([b, n, 3, heads, hd]).permute([2, 0, 3, 1, 4]);
    let part = |i: usize| -> Tensor<4> {
        qkv.clone()
            .slice_dim(0, i..i + 1)
            .reshape([b, heads, n, hd])
    };
    (part(0), part(1), part(2))
}
