//! The fused attention's contract in plain Burn primitive ops, for every backend without our kernels (Flex,
//! the CPU backend training and tests use): dense scores with an additive −∞ bias, a max-shifted softmax and
//! the same saved log-sum-exp, and the analytic backward (the same formulas as the WGSL kernels, densely).
//! f16 inputs are computed in f32 and the results given back in f16 (the lse stays f32), as on the GPU.

use burn::backend::{
    ops::FloatTensorOps, tensor::FloatTensor, Backend, Flex, Scalar, TensorMetadata,
};
use burn::tensor::{DType, FloatDType, Shape, TensorData};

use super::fused_op::{AttentionLayout, FusedAttentionBackend};

fn dims4<B: Backend>(t: &FloatTensor<B>) -> [usize; 4] {
    let shape = t.shape();
    [shape[0], shape[1], shape[2], shape[3]]
}

/// Masked, scaled scores `[B, H, S, S]` (−∞ where forbidden).
fn scores<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    layout: &AttentionLayout,
) -> FloatTensor<B> {
    let [b, h, s, _] = dims4::<B>(&q);
    let device = q.device();
    let raw = B::float_matmul(q, B::float_swap_dims(k, 2, 3));
    let scaled = B::float_mul_scalar(raw, Scalar::from(layout.scale()));
    let bias = B::float_from_data(TensorData::new(layout.dense_bias(), [1, 1, s, s]), &device);
    B::float_add(scaled, B::float_expand(bias, Shape::new([b, h, s, s])))
}

pub(crate) fn forward<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    v: FloatTensor<B>,
    layout: &AttentionLayout,
) -> (FloatTensor<B>, FloatTensor<B>) {
    let [b, h, s, _] = dims4::<B>(&q);
    let scores = scores::<B>(q, k, layout);
    let row_max = B::float_max_dim(scores.clone(), 3);
    let weights = B::float_exp(B::float_sub(scores, row_max.clone()));
    let row_sum = B::float_sum_dim(weights.clone(), 3);
    let out = B::float_div(B::float_matmul(weights, v), row_sum.clone());
    let lse = B::float_add(row_max, B::float_log(row_sum));
    (out, B::float_reshape(lse, Shape::new([b, h, s])))
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn backward<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    v: FloatTensor<B>,
    out: FloatTensor<B>,
    lse: FloatTensor<B>,
    dout: FloatTensor<B>,
    layout: &AttentionLayout,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let [b, h, s, _] = dims4::<B>(&q);
    let scale = Scalar::from(layout.scale());
    let lse = B::float_reshape(lse, Shape::new([b, h, s, 1]));
    let p = B::float_exp(B::float_sub(scores::<B>(q.clone(), k.clone(), layout), lse));
    let dv = B::float_matmul(B::float_swap_dims(p.clone(), 2, 3), dout.clone());
    let dp = B::float_matmul(dout.clone(), B::float_swap_dims(v, 2, 3));
    let delta = B::float_sum_dim(B::float_mul(dout, out), 3);
    let ds = B::float_mul(p, B::float_sub(dp, delta));
    let dq = B::float_mul_scalar(B::float_matmul(ds.clone(), k), scale);
    let dk = B::float_mul_scalar(B::float_matmul(B::float_swap_dims(ds, 2, 3), q), scale);
    (dq, dk, dv)
}

/// `t` in f32 (the plain path computes in f32 whatever the inputs' type, as the kernels do).
fn in_f32(t: FloatTensor<Flex>) -> FloatTensor<Flex> {
    match t.dtype() {
        DType::F32 => t,
        _ => Flex::float_cast(t, FloatDType::F32),
    }
}

/// `t` (f32) in the inputs' type `dtype`.
fn in_dtype(t: FloatTensor<Flex>, dtype: DType) -> FloatTensor<Flex> {
    match dtype {
        DType::F16 => Flex::float_cast(t, FloatDType::F16),
        _ => t,
    }
}

impl FusedAttentionBackend for Flex {
    fn fused_masked_attention_forward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let dtype = q.dtype();
        let (out, lse) = forward::<Self>(in_f32(q), in_f32(k), in_f32(v), &layout);
        (in_dtype(out, dtype), lse)
    }

    fn fused_masked_attention_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        out: FloatTensor<Self>,
        lse: FloatTensor<Self>,
        dout: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let dtype = q.dtype();
        let (dq, dk, dv) = backward::<Self>(
            in_f32(q),
            in_f32(k),
            in_f32(v),
            in_f32(out),
            in_f32(lse),
            in_f32(dout),
            &layout,
        );
        (
            in_dtype(dq, dtype),
            in_dtype(dk, dtype),
            in_dtype(dv, dtype),
        )
    }
}
