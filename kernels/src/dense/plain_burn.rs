//! The dense products in Burn's own ops, for any backend (and its gradients under Autodiff).

use burn::backend::{tensor::FloatTensor, Backend, Shape, TensorMetadata};
use burn::tensor::ops::ConvOptions;

pub(crate) fn linear<B: Backend>(
    x: FloatTensor<B>,
    weight_t: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
) -> FloatTensor<B> {
    let product = B::float_matmul(x, weight_t);
    match bias {
        None => product,
        Some(bias) => {
            let outputs = bias.shape().num_elements();
            B::float_add(product, B::float_reshape(bias, Shape::from([1, outputs])))
        }
    }
}

pub(crate) fn conv2d<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
    stride: usize,
    padding: usize,
) -> FloatTensor<B> {
    B::conv2d(
        x,
        weight,
        bias,
        ConvOptions::new([stride; 2], [padding; 2], [1, 1], 1),
    )
}
