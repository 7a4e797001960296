//! The op's trait (Burn's own attention by default: the Cube and Autodiff implementations) and the
//! public function.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::wgpu::CubeBackend;
use burn::backend::{
    backend_extension, tensor::FloatTensor, Backend, Shape, Slice, TensorMetadata,
};
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::Tensor;

#[backend_extension(Cube, Flex, Autodiff)]
pub trait QkvAttentionBackend: Backend {
    /// `softmax(q kᵀ · scale + bias) v` per head of a fused projection `[B, N, 3 · heads · d]` (all q,
    /// then all k, then all v; or, with `heads_then_parts`, each head's q, k, v side by side), `bias`
    /// `[heads, N, N]` shared by the B items and added only when `with_bias`; heads merged back:
    /// `[B, N, heads · d]`. By default the heads split out and Burn's attention op; Flex has its host
    /// kernel.
    fn qkv_attention(
        qkv: FloatTensor<Self>,
        heads: usize,
        heads_then_parts: bool,
        scale: f64,
        bias: FloatTensor<Self>,
        with_bias: bool,
    ) -> FloatTensor<Self> {
        let bias = with_bias.then_some(bias);
        burn_qkv_attention::<Self>(qkv, heads, heads_then_parts, scale, bias)
    }
}

/// The heads split out of the projection, Burn's attention, the heads merged back.
pub(super) fn burn_qkv_attention<B: Backend>(
    qkv: FloatTensor<B>,
    heads: usize,
    heads_then_parts: bool,
    scale: f64,
    bias: Option<FloatTensor<B>>,
) -> FloatTensor<B> {
    let dims = qkv.shape();
    let (b, n, c3) = (dims[0], dims[1], dims[2]);
    let hd = c3 / 3 / heads;
    // [3, B, heads, N, d] either way.
    let split = if heads_then_parts {
        B::float_permute(
            B::float_reshape(qkv, Shape::from([b, n, heads, 3, hd])),
            &[3, 0, 2, 1, 4],
        )
    } else {
        B::float_permute(
            B::float_reshape(qkv, Shape::from([b, n, 3, heads, hd])),
            &[2, 0, 3, 1, 4],
        )
    };
    let whole = |len: usize| Slice::new(0, Some(len as isize), 1);
    let part = |i: usize| {
        let slices = [
            Slice::new(i as isize, Some(i as isize + 1), 1),
            whole(b),
            whole(heads),
            whole(n),
            whole(hd),
        ];
        B::float_reshape(
            B::float_slice(split.clone(), &slices),
            Shape::from([b, heads, n, hd]),
        )
    };
    let options = AttentionModuleOptions {
        scale: Some(scale),
        softcap: None,
        is_causal: false,
    };
    let bias = bias.map(|t| {
        let per_item = B::float_reshape(t, Shape::from([1, heads, n, n]));
        B::float_expand(per_item, Shape::from([b, heads, n, n]))
    });
    let out = B::attention(part(0), part(1), part(2), None, bias, options);
    B::float_reshape(
        B::float_permute(out, &[0, 2, 1, 3]),
        Shape::from([b, n, heads * hd]),
    )
}

impl QkvAttentionBackend for CubeBackend {}

impl<B: Backend + QkvAttentionBackend, C: CheckpointStrategy> QkvAttentionBackend
    for Autodiff<B, C>
{
}

pub use super::host_kernel::QkvLayout;

/// timm's (and DINOv2's) unmasked multi-head self-attention core on a fused `qkv` projection `[B, N, 3C]`:
/// `softmax(q kᵀ / sqrt(C/heads)) v`, heads merged back, `[B, N, C]` (before the output projection), on
/// `qkv`'s device.
///
/// # Panics
/// If the projection's width is not `3 · heads · d`.
pub fn qkv_self_attention(qkv: Tensor<3>, heads: usize) -> Tensor<3> {
    qkv_attention(qkv, heads, QkvLayout::PartsThenHeads, None)
}

/// `softmax(q kᵀ / sqrt(d) + bias) v` per head of a fused projection `[B, N, 3 · heads · d]` laid out as
/// `layout`, `bias` `[heads, N, N]` shared by the B items (a window attention's offset biases), heads
/// merged back: `[B, N, heads · d]`, on `qkv`'s device.
///
/// # Panics
/// If the projection's width is not `3 · heads · d` or the bias is not `[heads, N, N]`.
pub fn qkv_attention(
    qkv: Tensor<3>,
    heads: usize,
    layout: QkvLayout,
    bias: Option<Tensor<3>>,
) -> Tensor<3> {
    let [_, n, c3] = qkv.dims();
    assert!(
        heads > 0 && c3 % (3 * heads) == 0,
        "qkv attention: width {c3} is not 3 × {heads} heads"
    );
    if let Some(b) = &bias {
        assert_eq!(b.dims(), [heads, n, n], "qkv attention: bias shape");
    }
    let scale = ((c3 / 3 / heads) as f64).powf(-0.5);
    let with_bias = bias.is_some();
    let bias = bias.unwrap_or_else(|| Tensor::zeros([1, 1, 1], &qkv.device()));
    Tensor::from_dispatch(
        <burn::backend::Dispatch as QkvAttentionBackend>::qkv_attention(
            qkv.into_dispatch(),
            heads,
            layout == QkvLayout::HeadsThenParts,
            scale,
            bias.into_dispatch(),
            with_bias,
        ),
    )
}
