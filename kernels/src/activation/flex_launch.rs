//! Softmax and GELU on Flex: the host kernels straight on the tensors' f32 storage (Flex tensors live in
//! host memory), or Flex's own ops for other float types.

use burn::backend::ops::{ActivationOps, FloatTensorOps};
use burn::backend::{tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;

use super::activation_op::{burn_softmax_last, ActivationBackend};
use super::host_kernel;

impl ActivationBackend for Flex {
    fn softmax_last(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let shape = x.shape();
        let Some(&row_len) = shape.as_slice().last() else {
            return x;
        };
        let contiguous = x.to_contiguous();
        match contiguous.as_slice::<f32>() {
            Some(values) => {
                let out = host_kernel::softmax_rows(values, row_len);
                Self::float_from_data(TensorData::new(out, shape), &contiguous.device())
            }
            None => burn_softmax_last::<Self>(x),
        }
    }

    fn gelu_exact(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let contiguous = x.to_contiguous();
        match contiguous.as_slice::<f32>() {
            Some(values) => {
                let out = host_kernel::gelu(values);
                Self::float_from_data(TensorData::new(out, x.shape()), &contiguous.device())
            }
            None => Self::gelu(x),
        }
    }
}
