//! Softmax and GELU on Flex: the host kernels straight on the tensors' f32 storage (Flex tensors live in
//! host memory), or Flex's own ops for other float types.

use burn::backend::ops::{ActivationOps, FloatTensorOps};
use burn::backend::{tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;

use super::activation_op::{burn_scaled_softmax_last, burn_softmax_last, ActivationBackend};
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

    fn scaled_softmax_last(
        x: FloatTensor<Self>,
        scale: f64,
        bias: FloatTensor<Self>,
        with_bias: bool,
    ) -> FloatTensor<Self> {
        let shape = x.shape();
        let dims = shape.as_slice();
        let Some(&row_len) = dims.last() else {
            return x;
        };
        // The bias runs on the host only when it repeats whole along x's trailing axes: its leading axes
        // of length 1, the rest equal to x's (a window attention's [1, heads, n, n] over [windows, ...]).
        let bias_shape = bias.shape();
        let b_dims = bias_shape.as_slice();
        let leading = b_dims.iter().take_while(|&&d| d == 1).count();
        let repeats_whole = b_dims.len() == dims.len()
            && (leading..dims.len()).all(|i| b_dims[i] == dims[i])
            && leading < dims.len();
        let xc = x.to_contiguous();
        let bc = bias.to_contiguous();
        let host = match (xc.as_slice::<f32>(), bc.as_slice::<f32>()) {
            (Some(values), Some(bias_values)) if !with_bias || repeats_whole => {
                let affine = host_kernel::ScoreAffine {
                    scale: scale as f32,
                    bias: with_bias.then_some(bias_values),
                };
                Some(host_kernel::softmax_rows_of_scores(values, row_len, affine))
            }
            _ => None,
        };
        match host {
            Some(out) => Self::float_from_data(TensorData::new(out, shape), &xc.device()),
            None => burn_scaled_softmax_last::<Self>(x, scale, with_bias.then_some(bias)),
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
