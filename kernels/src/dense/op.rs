//! The ops' trait (Burn's own ops by default: the Cube and Autodiff implementations) and the public
//! functions.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::wgpu::CubeBackend;
use burn::backend::{backend_extension, tensor::FloatTensor, Backend};
use burn::tensor::Tensor;

use super::plain_burn;

#[backend_extension(Cube, Flex, Autodiff)]
pub trait DenseBackend: Backend {
    /// `x · weight_t (+ bias)` for `x` `[rows, in]`, `weight_t` `[in, out]`, `bias` `[out]`, added only
    /// when `with_bias` (Burn 0.22's extension macro does not route `Option` tensors). By default Burn's
    /// matmul and add (the cubecl backend, Autodiff); Flex has its host kernel.
    fn linear_rows(
        x: FloatTensor<Self>,
        weight_t: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
    ) -> FloatTensor<Self> {
        plain_burn::linear::<Self>(x, weight_t, with_bias.then_some(bias))
    }

    /// An ungrouped convolution of `[B, C_in, H, W]` with `[C_out, C_in, k, k]` (+ `bias` `[C_out]` when
    /// `with_bias`). By default Burn's conv2d; Flex has its host kernel.
    fn conv2d_ungrouped(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        with_bias: bool,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        plain_burn::conv2d::<Self>(x, weight, with_bias.then_some(bias), stride, padding)
    }
}

impl DenseBackend for CubeBackend {}

impl<B: Backend + DenseBackend, C: CheckpointStrategy> DenseBackend for Autodiff<B, C> {}

/// `x · weight_t + bias` (`[rows, in]` · `[in, out]` + `[out]`), on `x`'s device.
///
/// # Panics
/// If the shapes do not agree (they come from a layer's own parameters, so a mismatch is a bug).
pub fn linear(x: Tensor<2>, weight_t: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<2> {
    let ([_, inputs], [weight_in, outputs]) = (x.dims(), weight_t.dims());
    assert_eq!(inputs, weight_in, "linear: input width vs weight rows");
    if let Some(b) = &bias {
        assert_eq!(b.dims(), [outputs], "linear: bias length");
    }
    let with_bias = bias.is_some();
    let bias = bias.unwrap_or_else(|| Tensor::zeros([outputs], &x.device()));
    Tensor::from_dispatch(<burn::backend::Dispatch as DenseBackend>::linear_rows(
        x.into_dispatch(),
        weight_t.into_dispatch(),
        bias.into_dispatch(),
        with_bias,
    ))
}

/// The ungrouped convolution of `x` (`[B, C_in, H, W]`) with `weight` (`[C_out, C_in, k, k]`), stride and
/// zero padding the same on both axes, plus `bias`, on `x`'s device.
///
/// # Panics
/// If the shapes do not agree, the kernel is not square or is larger than the padded input, or the
/// stride is 0.
pub fn conv2d_ungrouped(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: usize,
    padding: usize,
) -> Tensor<4> {
    let ([_, inputs, h, w], [outputs, weight_in, kh, kw]) = (x.dims(), weight.dims());
    assert_eq!(inputs, weight_in, "conv2d: input channels vs weight");
    assert_eq!(kh, kw, "conv2d: square kernels only");
    assert!(
        stride >= 1 && kh <= h.min(w) + 2 * padding,
        "conv2d: kernel {kh}, stride {stride} on {h}×{w} padded by {padding}"
    );
    if let Some(b) = &bias {
        assert_eq!(b.dims(), [outputs], "conv2d: bias length");
    }
    let with_bias = bias.is_some();
    let bias = bias.unwrap_or_else(|| Tensor::zeros([outputs], &x.device()));
    Tensor::from_dispatch(<burn::backend::Dispatch as DenseBackend>::conv2d_ungrouped(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        with_bias,
        stride,
        padding,
    ))
}
