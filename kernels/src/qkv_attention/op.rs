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
    /// `softmax(q kᵀ · scale) v` per head of a fused projection `[B, N, 3 · heads · d]` (q, k, v blocks,
    /// each split into `heads`), heads merged back: `[B, N, heads · d]`. By default the heads split out
    /// and Burn's attention op; Flex has its host kernel.
    fn qkv_attention(qkv: FloatTensor<Self>, heads: usize, scale: f64) -> FloatTensor<Self> {
        burn_qkv_attention::<Self>(qkv, heads, scale)
    }
}

/// The heads split out of the projection, Burn's attention, the heads merged back.
pub(super) fn burn_qkv_attention<B: Backend>(
    qkv: FloatTensor<B>,
    heads: usize,
    scale: f64,
) -> FloatTensor<B> {
    let dims = qkv.shape();
    let (b, n, c3) = (dims[0], dims[1], dims[2]);
    let hd = c3 / 3 / heads;
    let split = B::float_permute(
        B::float_reshape(qkv, Shape::from([b, n, 3, heads, hd])),
        &[2, 0, 3, 1, 4],
    );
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
    let out = B::attention(part(0), part(1), part(2), None, None, options);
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

/// timm's (and DINOv2's) unmasked multi-head self-attention core on a fused `qkv` projection `[B, N, 3C]`:
/// `softmax(q kᵀ / sqrt(C/heads)) v`, heads merged back, `[B, N, C]` (before the output projection), on
/// `qkv`'s device.
///
/// # Panics
/// If the projection's width is not `3 · heads · d`.
pub fn qkv_self_attention(qkv: Tensor<3>, heads: usize) -> Tensor<3> {
    let [_, _, c3] = qkv.dims();
    assert!(
        heads > 0 && c3 % (3 * heads) == 0,
        "qkv attention: width {c3} is not 3 × {heads} heads"
    );
    let scale = ((c3 / 3 / heads) as f64).powf(-0.5);
    Tensor::from_dispatch(
        <burn::backend::Dispatch as QkvAttentionBackend>::qkv_attention(
            qkv.into_dispatch(),
            heads,
            scale,
        ),
    )
}
