//! The attention on Flex: the host kernel on the projection's f32 storage, or Burn's attention for other
//! float types.

use burn::backend::ops::FloatTensorOps;
use burn::backend::{tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;

use super::host_kernel::{self, QkvLayout, QkvShape};
use super::op::{burn_qkv_attention, QkvAttentionBackend};

impl QkvAttentionBackend for Flex {
    fn qkv_attention(
        qkv: FloatTensor<Self>,
        heads: usize,
        heads_then_parts: bool,
        scale: f64,
        bias: FloatTensor<Self>,
        with_bias: bool,
    ) -> FloatTensor<Self> {
        let dims = qkv.shape();
        let shape = QkvShape {
            batch: dims[0],
            tokens: dims[1],
            heads,
            head_dim: dims[2] / 3 / heads,
            layout: if heads_then_parts {
                QkvLayout::HeadsThenParts
            } else {
                QkvLayout::PartsThenHeads
            },
        };
        let (contiguous, bias_contiguous) = (qkv.to_contiguous(), bias.to_contiguous());
        match (
            contiguous.as_slice::<f32>(),
            bias_contiguous.as_slice::<f32>(),
        ) {
            (Some(values), Some(table)) => {
                let table = with_bias.then_some(table);
                let out = host_kernel::qkv_attention(values, &shape, scale as f32, table);
                let out_dims = [shape.batch, shape.tokens, heads * shape.head_dim];
                Self::float_from_data(TensorData::new(out, out_dims), &contiguous.device())
            }
            _ => {
                let bias = with_bias.then_some(bias);
                burn_qkv_attention::<Self>(qkv, heads, heads_then_parts, scale, bias)
            }
        }
    }
}
