//! The dense products in Burn's own ops, for any backend (and its gradients under Autodiff).

use burn::backend::{tensor::FloatTensor, Backend, Shape, TensorMetadata};
use burn::tensor::ops::ConvOptions;

/// The epilogue's tensors in Burn's ops: `gelu?(residual + scale · y)` for the product `y` and its bias.
pub(crate) struct After<B: Backend> {
    /// One factor per channel, shaped to broadcast along the output's channel axis.
    pub scale: Option<FloatTensor<B>>,
    pub residual: Option<FloatTensor<B>>,
    pub gelu: bool,
}

impl<B: Backend> After<B> {
    /// The epilogue from the ops' flagged operands (the extension macro's stand-in for `Option`s: an
    /// operand whose flag is unset is a placeholder and dropped here).
    pub(crate) fn from_flags(
        (scale, with_scale): (FloatTensor<B>, bool),
        (residual, with_residual): (FloatTensor<B>, bool),
        gelu: bool,
    ) -> After<B> {
        After {
            scale: with_scale.then_some(scale),
            residual: with_residual.then_some(residual),
            gelu,
        }
    }

    /// `channel_shape`: the scale's shape for broadcasting (`[1, C]` or `[1, C, 1, 1]`).
    fn apply(self, y: FloatTensor<B>, channel_shape: Shape) -> FloatTensor<B> {
        let y = match self.scale {
            Some(scale) => B::float_mul(y, B::float_reshape(scale, channel_shape)),
            None => y,
        };
        let y = match self.residual {
            Some(residual) => B::float_add(y, residual),
            None => y,
        };
        if self.gelu {
            B::gelu(y)
        } else {
            y
        }
    }
}

pub(crate) fn linear<B: Backend>(
    x: FloatTensor<B>,
    weight_t: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
    after: After<B>,
) -> FloatTensor<B> {
    let outputs = weight_t.shape()[1];
    let product = B::float_matmul(x, weight_t);
    let y = match bias {
        None => product,
        Some(bias) => B::float_add(product, B::float_reshape(bias, Shape::from([1, outputs]))),
    };
    after.apply(y, Shape::from([1, outputs]))
}

pub(crate) fn conv2d<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
    (stride, padding, groups): (usize, usize, usize),
    after: After<B>,
) -> FloatTensor<B> {
    let outputs = weight.shape()[0];
    let y = B::conv2d(
        x,
        weight,
        bias,
        ConvOptions::new([stride; 2], [padding; 2], [1, 1], groups),
    );
    after.apply(y, Shape::from([1, outputs, 1, 1]))
}

/// A depthwise convolution of channels-last `x` (`[B, H, W, C]`) in Burn's ops: to planes, Burn's
/// grouped conv2d, back to channels last, then the epilogue.
pub(crate) fn depthwise_channels_last<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
    (stride, padding): (usize, usize),
    after: After<B>,
) -> FloatTensor<B> {
    let channels = weight.shape()[0];
    let planes = B::float_permute(x, &[0, 3, 1, 2]);
    let options = ConvOptions::new([stride; 2], [padding; 2], [1, 1], channels);
    let y = B::float_permute(B::conv2d(planes, weight, bias, options), &[0, 2, 3, 1]);
    after.apply(y, Shape::from([1, 1, 1, channels]))
}
