//! The dense products on Flex: the host kernels on the tensors' f32 storage, or Flex's own ops for other
//! float types.

use burn::backend::ops::FloatTensorOps;
use burn::backend::{tensor::FloatTensor, Flex, Shape, TensorMetadata};
use burn::tensor::TensorData;

use super::host_kernel::{self, ConvGeometry};
use super::op::DenseBackend;
use super::plain_burn;

/// `kernel` on the f32 storage of the input, weight and bias (each made contiguous) and the input's and
/// weight's shapes, its values and output shape as a Flex tensor; `None` when any operand is not f32.
fn on_host_f32<const D: usize>(
    [x, weight, bias]: [&FloatTensor<Flex>; 3],
    kernel: impl FnOnce([&[f32]; 3], &Shape, &Shape) -> (Vec<f32>, [usize; D]),
) -> Option<FloatTensor<Flex>> {
    let (xc, wc, bc) = (
        x.to_contiguous(),
        weight.to_contiguous(),
        bias.to_contiguous(),
    );
    let slices = [
        xc.as_slice::<f32>()?,
        wc.as_slice::<f32>()?,
        bc.as_slice::<f32>()?,
    ];
    let (values, shape) = kernel(slices, &xc.shape(), &wc.shape());
    Some(Flex::float_from_data(
        TensorData::new(values, shape),
        &xc.device(),
    ))
}

impl DenseBackend for Flex {
    fn linear_rows(
        x: FloatTensor<Self>,
        weight_t: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
    ) -> FloatTensor<Self> {
        let host = on_host_f32([&x, &weight_t, &bias], |[xs, ws, bs], x_dims, w_dims| {
            let (rows, inputs, outputs) = (x_dims[0], x_dims[1], w_dims[1]);
            let bias = with_bias.then_some(bs);
            let out = host_kernel::linear(xs, rows, inputs, ws, outputs, bias);
            (out, [rows, outputs])
        });
        host.unwrap_or_else(|| plain_burn::linear::<Self>(x, weight_t, with_bias.then_some(bias)))
    }

    fn conv2d_ungrouped(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let host = on_host_f32([&x, &weight, &bias], |[xs, ws, bs], x_dims, w_dims| {
            let g = ConvGeometry {
                batch: x_dims[0],
                inputs: x_dims[1],
                height: x_dims[2],
                width: x_dims[3],
                outputs: w_dims[0],
                kernel: w_dims[2],
                stride,
                padding,
            };
            let out = host_kernel::conv2d(xs, &g, ws, with_bias.then_some(bs));
            (out, [g.batch, g.outputs, g.out_height(), g.out_width()])
        });
        host.unwrap_or_else(|| {
            plain_burn::conv2d::<Self>(x, weight, with_bias.then_some(bias), stride, padding)
        })
    }
}
