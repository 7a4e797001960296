//! The op's trait (plain Burn ops by default: the Cube and Autodiff implementations) and the public
//! function.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::wgpu::CubeBackend;
use burn::backend::{backend_extension, tensor::FloatTensor, Backend};
use burn::tensor::Tensor;
use deltavla_core::taps::AxisTaps;

use super::plain_burn;

#[backend_extension(Cube, Flex, Autodiff)]
pub trait AxisTapsBackend: Backend {
    /// `out[.., o, ..] = Σ_t weight[o, t] · x[.., index[o, t], ..]` along `axis`, terms in `t` order.
    /// By default plain Burn ops (the cubecl backend, Autodiff); Flex has its host pass.
    fn apply_axis_taps(
        x: FloatTensor<Self>,
        axis: usize,
        taps: AxisTaps<f32>,
    ) -> FloatTensor<Self> {
        plain_burn::apply::<Self>(x, axis, &taps)
    }
}

impl AxisTapsBackend for CubeBackend {}

impl<B: Backend + AxisTapsBackend, C: CheckpointStrategy> AxisTapsBackend for Autodiff<B, C> {}

/// Applies `taps` along `axis` of `x`, on its device.
///
/// # Panics
/// If `axis` is out of range, the axis length is not `taps.input_len`, or the table is malformed (these
/// tables come from `deltavla_core::taps` for the very tensor, so a mismatch is a bug).
pub fn apply_axis_taps<const D: usize>(
    x: Tensor<D>,
    axis: usize,
    taps: &AxisTaps<f32>,
) -> Tensor<D> {
    let dims = x.dims();
    assert!(
        axis < D,
        "apply_axis_taps: axis {axis} of a rank-{D} tensor"
    );
    assert_eq!(
        dims[axis], taps.input_len,
        "apply_axis_taps: axis {axis} length"
    );
    assert_eq!(
        taps.index.len(),
        taps.output_len * taps.taps,
        "apply_axis_taps: index table"
    );
    assert_eq!(
        taps.weight.len(),
        taps.index.len(),
        "apply_axis_taps: weight table"
    );
    assert!(
        taps.index.iter().all(|&i| (i as usize) < taps.input_len),
        "apply_axis_taps: index beyond the axis"
    );
    Tensor::from_dispatch(
        <burn::backend::Dispatch as AxisTapsBackend>::apply_axis_taps(
            x.into_dispatch(),
            axis,
            taps.clone(),
        ),
    )
}
