//! The dense products on Flex: the host kernels on the tensors' f32 storage, or Flex's own ops for other
//! float types.

use burn::backend::ops::FloatTensorOps;
use burn::backend::{tensor::FloatTensor, Flex, Shape, TensorMetadata};
use burn::tensor::TensorData;

use super::depthwise;
use super::host_kernel::{self, ConvGeometry, Epilogue};
use super::op::DenseBackend;
use super::plain_burn::{self, After};

/// The operands after the product: bias, scale and residual with their flags, and the GELU flag.
struct Operands {
    bias: (FloatTensor<Flex>, bool),
    scale: (FloatTensor<Flex>, bool),
    residual: (FloatTensor<Flex>, bool),
    gelu: bool,
}

impl Operands {
    /// The same in Burn's ops, for the non-f32 fallback.
    fn into_plain(self) -> (Option<FloatTensor<Flex>>, After<Flex>) {
        let after = After::from_flags(self.scale, self.residual, self.gelu);
        (self.bias.1.then_some(self.bias.0), after)
    }
}

/// `kernel` on the f32 storage of the input, the weight and the epilogue's operands (each made
/// contiguous) and the input's and weight's shapes, its values and output shape as a Flex tensor;
/// `None` when any operand is not f32.
fn on_host_f32<const D: usize>(
    x: &FloatTensor<Flex>,
    weight: &FloatTensor<Flex>,
    after: &Operands,
    kernel: impl FnOnce(&[f32], &[f32], Epilogue<'_>, &Shape, &Shape) -> (Vec<f32>, [usize; D]),
) -> Option<FloatTensor<Flex>> {
    let (xc, wc) = (x.to_contiguous(), weight.to_contiguous());
    let (bc, sc, rc) = (
        after.bias.0.to_contiguous(),
        after.scale.0.to_contiguous(),
        after.residual.0.to_contiguous(),
    );
    let epilogue = Epilogue {
        bias: Some(bc.as_slice::<f32>()?).filter(|_| after.bias.1),
        scale: Some(sc.as_slice::<f32>()?).filter(|_| after.scale.1),
        residual: Some(rc.as_slice::<f32>()?).filter(|_| after.residual.1),
        gelu: after.gelu,
    };
    let (xs, ws) = (xc.as_slice::<f32>()?, wc.as_slice::<f32>()?);
    let (values, shape) = kernel(xs, ws, epilogue, &xc.shape(), &wc.shape());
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
        scale: FloatTensor<Self>,
        with_scale: bool,
        residual: FloatTensor<Self>,
        with_residual: bool,
        gelu: bool,
    ) -> FloatTensor<Self> {
        let after = Operands {
            bias: (bias, with_bias),
            scale: (scale, with_scale),
            residual: (residual, with_residual),
            gelu,
        };
        let host = on_host_f32(&x, &weight_t, &after, |xs, ws, epilogue, x_dims, w_dims| {
            let (rows, inputs, outputs) = (x_dims[0], x_dims[1], w_dims[1]);
            let out = host_kernel::linear(xs, rows, inputs, ws, outputs, epilogue);
            (out, [rows, outputs])
        });
        host.unwrap_or_else(|| {
            let (bias, after) = after.into_plain();
            plain_burn::linear::<Self>(x, weight_t, bias, after)
        })
    }

    fn conv2d_then(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
        stride: usize,
        padding: usize,
        groups: usize,
        scale: FloatTensor<Self>,
        with_scale: bool,
        residual: FloatTensor<Self>,
        with_residual: bool,
        gelu: bool,
    ) -> FloatTensor<Self> {
        let after = Operands {
            bias: (bias, with_bias),
            scale: (scale, with_scale),
            residual: (residual, with_residual),
            gelu,
        };
        let depthwise = groups > 1 && groups == x.shape()[1] && groups == weight.shape()[0];
        if groups != 1 && !depthwise {
            let (bias, after) = after.into_plain();
            return plain_burn::conv2d::<Self>(x, weight, bias, (stride, padding, groups), after);
        }
        let host = on_host_f32(&x, &weight, &after, |xs, ws, epilogue, x_dims, w_dims| {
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
            let out = if depthwise {
                depthwise::depthwise_conv2d(xs, &g, ws, epilogue)
            } else {
                host_kernel::conv2d(xs, &g, ws, epilogue)
            };
            (out, [g.batch, g.outputs, g.out_height(), g.out_width()])
        });
        host.unwrap_or_else(|| {
            let (bias, after) = after.into_plain();
            plain_burn::conv2d::<Self>(x, weight, bias, (stride, padding, groups), after)
        })
    }

    fn depthwise_conv2d_channels_last(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
        stride: usize,
        padding: usize,
        scale: FloatTensor<Self>,
        with_scale: bool,
        residual: FloatTensor<Self>,
        with_residual: bool,
        gelu: bool,
    ) -> FloatTensor<Self> {
        let after = Operands {
            bias: (bias, with_bias),
            scale: (scale, with_scale),
            residual: (residual, with_residual),
            gelu,
        };
        let host = on_host_f32(&x, &weight, &after, |xs, ws, epilogue, x_dims, w_dims| {
            let g = ConvGeometry {
                batch: x_dims[0],
                inputs: x_dims[3],
                height: x_dims[1],
                width: x_dims[2],
                outputs: w_dims[0],
                kernel: w_dims[2],
                stride,
                padding,
            };
            let out = depthwise::depthwise_conv2d_channels_last(xs, &g, ws, epilogue);
            (out, [g.batch, g.out_height(), g.out_width(), g.outputs])
        });
        host.unwrap_or_else(|| {
            let (bias, after) = after.into_plain();
            plain_burn::depthwise_channels_last::<Self>(x, weight, bias, (stride, padding), after)
        })
    }
}
