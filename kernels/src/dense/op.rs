//! The ops' trait (Burn's own ops by default: the Cube and Autodiff implementations) and the public
//! functions.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::wgpu::CubeBackend;
use burn::backend::{backend_extension, tensor::FloatTensor, Backend};
use burn::tensor::Tensor;

use super::plain_burn::{self, After};

/// Burn 0.22's extension macro does not route `Option` tensors, so each optional operand travels as a
/// tensor (a one-element placeholder when absent) and a flag.
#[backend_extension(Cube, Flex, Autodiff)]
pub trait DenseBackend: Backend {
    /// `gelu?(residual + scale · (x · weight_t + bias))` for `x` `[rows, in]`, `weight_t` `[in, out]`,
    /// `bias` and `scale` `[out]` and `residual` `[rows, out]`, each used only when its flag is set and
    /// the GELU applied only when `gelu`. By default Burn's matmul, adds and GELU (the cubecl backend, Autodiff); Flex has
    /// its host kernel.
    #[allow(clippy::too_many_arguments)]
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
        let after = After::from_flags((scale, with_scale), (residual, with_residual), gelu);
        plain_burn::linear::<Self>(x, weight_t, with_bias.then_some(bias), after)
    }

    /// `gelu?(residual + scale · (conv(x, weight) + bias))`: a convolution of `[B, C_in, H, W]` with
    /// `[C_out, C_in / groups, k, k]`, `bias` and `scale` `[C_out]` and `residual` of the output's shape,
    /// each used when flagged. By default Burn's conv2d, multiply, add and GELU; Flex has host kernels
    /// for ungrouped and depthwise convolutions.
    #[allow(clippy::too_many_arguments)]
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
        let after = After::from_flags((scale, with_scale), (residual, with_residual), gelu);
        let bias = with_bias.then_some(bias);
        plain_burn::conv2d::<Self>(x, weight, bias, (stride, padding, groups), after)
    }

    /// `gelu?(residual + scale · (depthwise(x, weight) + bias))` for channels-last `x` `[B, H, W, C]`,
    /// `weight` `[C, 1, k, k]`, output and residual `[B, H', W', C]`; each operand used when flagged.
    /// By default Burn's grouped conv2d between two permutes; Flex has its host kernel.
    #[allow(clippy::too_many_arguments)]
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
        let after = After::from_flags((scale, with_scale), (residual, with_residual), gelu);
        let bias = with_bias.then_some(bias);
        plain_burn::depthwise_channels_last::<Self>(x, weight, bias, (stride, padding), after)
    }
}

impl DenseBackend for CubeBackend {}

impl<B: Backend + DenseBackend, C: CheckpointStrategy> DenseBackend for Autodiff<B, C> {}

/// What follows a dense product in the same op, in this order: a factor per output channel (a ViT's
/// LayerScale), a residual of the output's shape added, PyTorch's exact GELU. On Flex none of them is a
/// pass over memory of its own.
#[derive(Debug, Clone)]
pub struct Then<const D: usize> {
    pub scale: Option<Tensor<1>>,
    pub residual: Option<Tensor<D>>,
    pub gelu: bool,
}

impl<const D: usize> Then<D> {
    /// The product (and its bias) alone.
    pub fn nothing() -> Then<D> {
        Then {
            scale: None,
            residual: None,
            gelu: false,
        }
    }

    /// The GELU of the product.
    pub fn gelu() -> Then<D> {
        Then {
            scale: None,
            residual: None,
            gelu: true,
        }
    }

    /// `residual` plus the product.
    pub fn plus(residual: Tensor<D>) -> Then<D> {
        Then {
            scale: None,
            residual: Some(residual),
            gelu: false,
        }
    }

    /// `residual` plus the product (and bias) scaled per output channel.
    pub fn plus_scaled(residual: Tensor<D>, scale: Tensor<1>) -> Then<D> {
        Then {
            scale: Some(scale),
            ..Then::plus(residual)
        }
    }

    /// The GELU after whatever else this adds.
    pub fn then_gelu(self) -> Then<D> {
        Then { gelu: true, ..self }
    }

    /// The scale and residual as the op's operands and flags (one-element placeholders when absent).
    fn operands(
        self,
        out_dims: [usize; D],
        channels: usize,
        device: &burn::prelude::Device,
    ) -> Operands<D> {
        let scale = match self.scale {
            Some(s) => {
                assert_eq!(s.dims(), [channels], "dense product: scale length");
                (s, true)
            }
            None => (Tensor::zeros([1], device), false),
        };
        let residual = match self.residual {
            Some(r) => {
                assert_eq!(r.dims(), out_dims, "dense product: residual shape");
                (r, true)
            }
            None => (Tensor::zeros([1; D], device), false),
        };
        Operands {
            scale,
            residual,
            gelu: self.gelu,
        }
    }
}

/// A [`Then`] as the op's operands.
struct Operands<const D: usize> {
    scale: (Tensor<1>, bool),
    residual: (Tensor<D>, bool),
    gelu: bool,
}

/// The bias as the op's operand and flag (zeros when absent), checked to have one value per channel.
fn bias_operand(
    bias: Option<Tensor<1>>,
    channels: usize,
    device: &burn::prelude::Device,
    what: &str,
) -> (Tensor<1>, bool) {
    match bias {
        Some(b) => {
            assert_eq!(b.dims(), [channels], "{what}: bias length");
            (b, true)
        }
        None => (Tensor::zeros([channels], device), false),
    }
}

/// The output height and width of a square `kernel` over `h`×`w` at `stride` and zero `padding`.
///
/// # Panics
/// If the kernel is not square, is larger than the padded input, or the stride is 0.
fn spatial_output(
    (h, w): (usize, usize),
    (kh, kw): (usize, usize),
    (stride, padding): (usize, usize),
    what: &str,
) -> (usize, usize) {
    assert_eq!(kh, kw, "{what}: square kernels only");
    assert!(
        stride >= 1 && kh <= h.min(w) + 2 * padding,
        "{what}: kernel {kh}, stride {stride} on {h}×{w} padded by {padding}"
    );
    (
        (h + 2 * padding - kh) / stride + 1,
        (w + 2 * padding - kh) / stride + 1,
    )
}

/// `x · weight_t + bias`, then `then` (`[rows, in]` · `[in, out]` + `[out]`), on `x`'s device.
///
/// # Panics
/// If the shapes do not agree (they come from a layer's own parameters, so a mismatch is a bug).
pub fn linear(
    x: Tensor<2>,
    weight_t: Tensor<2>,
    bias: Option<Tensor<1>>,
    then: Then<2>,
) -> Tensor<2> {
    let ([rows, inputs], [weight_in, outputs]) = (x.dims(), weight_t.dims());
    assert_eq!(inputs, weight_in, "linear: input width vs weight rows");
    let device = x.device();
    let (bias, with_bias) = bias_operand(bias, outputs, &device, "linear");
    let after = then.operands([rows, outputs], outputs, &device);
    Tensor::from_dispatch(<burn::backend::Dispatch as DenseBackend>::linear_rows(
        x.into_dispatch(),
        weight_t.into_dispatch(),
        bias.into_dispatch(),
        with_bias,
        after.scale.0.into_dispatch(),
        after.scale.1,
        after.residual.0.into_dispatch(),
        after.residual.1,
        after.gelu,
    ))
}

/// The convolution of `x` (`[B, C_in, H, W]`) with `weight` (`[C_out, C_in / groups, k, k]`), stride
/// and zero padding the same on both axes, plus `bias`, then `then`, on `x`'s device.
///
/// # Panics
/// If the shapes do not agree, the kernel is not square or is larger than the padded input, or the
/// stride or the group count is 0.
pub fn conv2d(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    (stride, padding, groups): (usize, usize, usize),
    then: Then<4>,
) -> Tensor<4> {
    let ([batch, inputs, h, w], [outputs, weight_in, kh, kw]) = (x.dims(), weight.dims());
    assert!(
        groups >= 1 && inputs == weight_in * groups && outputs % groups == 0,
        "conv2d: {inputs} input channels, {outputs} outputs of {weight_in} in {groups} groups"
    );
    let (oh, ow) = spatial_output((h, w), (kh, kw), (stride, padding), "conv2d");
    let device = x.device();
    let (bias, with_bias) = bias_operand(bias, outputs, &device, "conv2d");
    let out_dims = [batch, outputs, oh, ow];
    let after = then.operands(out_dims, outputs, &device);
    Tensor::from_dispatch(<burn::backend::Dispatch as DenseBackend>::conv2d_then(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        with_bias,
        stride,
        padding,
        groups,
        after.scale.0.into_dispatch(),
        after.scale.1,
        after.residual.0.into_dispatch(),
        after.residual.1,
        after.gelu,
    ))
}

/// The depthwise convolution of channels-last `x` (`[B, H, W, C]`, a ViT's tokens as a map) with `weight`
/// (`[C, 1, k, k]`), stride and zero padding the same on both axes, plus `bias`, then `then` (a residual
/// laid out as the output, `[B, H', W', C]`), on `x`'s device.
///
/// # Panics
/// If the shapes do not agree, the kernel is not square or is larger than the padded input, or the
/// stride is 0.
pub fn depthwise_conv2d_channels_last(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    (stride, padding): (usize, usize),
    then: Then<4>,
) -> Tensor<4> {
    let ([batch, h, w, channels], [outputs, per_group, kh, kw]) = (x.dims(), weight.dims());
    assert!(
        outputs == channels && per_group == 1,
        "depthwise conv2d: weight {outputs}×{per_group} for {channels} channels"
    );
    let what = "depthwise conv2d";
    let (oh, ow) = spatial_output((h, w), (kh, kw), (stride, padding), what);
    let device = x.device();
    let (bias, with_bias) = bias_operand(bias, channels, &device, what);
    let out_dims = [batch, oh, ow, channels];
    let after = then.operands(out_dims, channels, &device);
    Tensor::from_dispatch(
        <burn::backend::Dispatch as DenseBackend>::depthwise_conv2d_channels_last(
            x.into_dispatch(),
            weight.into_dispatch(),
            bias.into_dispatch(),
            with_bias,
            stride,
            padding,
            after.scale.0.into_dispatch(),
            after.scale.1,
            after.residual.0.into_dispatch(),
            after.residual.1,
            after.gelu,
        ),
    )
}
