//! The dense products on Flex: the host kernels on the tensors' f32 storage, or Flex's own ops for other
//! float types.

use burn::backend::ops::FloatTensorOps;
use burn::backend::{tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;

use super::host_kernel::{self, ConvGeometry};
use super::op::DenseBackend;
use super::plain_burn;

impl DenseBackend for Flex {
    fn linear_rows(
        x: FloatTensor<Self>,
        weight_t: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
    ) -> FloatTensor<Self> {
        let (xc, wc) = (x.to_contiguous(), weight_t.to_contiguous());
        let bc = bias.to_contiguous();
        let (Some(xs), Some(ws), Some(bs)) = (
            xc.as_slice::<f32>(),
            wc.as_slice::<f32>(),
            bc.as_slice::<f32>(),
        ) else {
            return plain_burn::linear::<Self>(x, weight_t, with_bias.then_some(bias));
        };
        let (x_dims, w_dims) = (xc.shape(), wc.shape());
        let (rows, inputs, outputs) = (x_dims[0], x_dims[1], w_dims[1]);
        let out = host_kernel::linear(xs, rows, inputs, ws, outputs, with_bias.then_some(bs));
        Self::float_from_data(TensorData::new(out, [rows, outputs]), &xc.device())
    }

    fn conv2d_ungrouped(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let (xc, wc) = (x.to_contiguous(), weight.to_contiguous());
        let bc = bias.to_contiguous();
        let (Some(xs), Some(ws), Some(bs)) = (
            xc.as_slice::<f32>(),
            wc.as_slice::<f32>(),
            bc.as_slice::<f32>(),
        ) else {
            return plain_burn::conv2d::<Self>(
                x,
                weight,
                with_bias.then_some(bias),
                stride,
                padding,
            );
        };
        let (x_dims, w_dims) = (xc.shape(), wc.shape());
        let geometry = ConvGeometry {
            batch: x_dims[0],
            inputs: x_dims[1],
            height: x_dims[2],
            width: x_dims[3],
            outputs: w_dims[0],
            kernel: w_dims[2],
            stride,
            padding,
        };
        let out = host_kernel::conv2d(xs, &geometry, ws, with_bias.then_some(bs));
        let shape = [
            geometry.batch,
            geometry.outputs,
            geometry.out_height(),
            geometry.out_width(),
        ];
        Self::float_from_data(TensorData::new(out, shape), &xc.device())
    }
}
