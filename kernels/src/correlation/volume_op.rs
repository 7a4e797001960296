//! The correlation volume as a Burn op (backend extension): the WGSL kernel on the cubecl backend, plain
//! Burn ops on Flex. Label models run it for inference only, so under Autodiff it runs on the inner values
//! and the result is detached.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::{backend_extension, tensor::FloatTensor, AutodiffBackend, Backend};
use burn::tensor::Tensor;

use super::plain_burn;
use super::volume::CorrelationVolume;
use crate::error::Result;

/// maps `[M, C, H, W]`, centres `[M, N, 2]`, support `[B, N, C, (2r+1)²]` (f32) → `[M, N, (2r+1)⁴]`; see
/// [`CorrelationVolume`] for the definition.
#[backend_extension(Cube, Flex, Autodiff)]
pub trait CorrelationBackend: Backend {
    fn correlation_volume(
        maps: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        support: FloatTensor<Self>,
        radius: usize,
    ) -> FloatTensor<Self>;
}

impl<B: Backend + CorrelationBackend, C: CheckpointStrategy> CorrelationBackend for Autodiff<B, C> {
    fn correlation_volume(
        maps: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        support: FloatTensor<Self>,
        radius: usize,
    ) -> FloatTensor<Self> {
        Self::from_inner(B::correlation_volume(
            Self::inner(maps),
            Self::inner(centres),
            Self::inner(support),
            radius,
        ))
    }
}

/// The correlation volume of every frame and query (see [`CorrelationVolume`]), on the inputs' device.
pub fn correlation_volume(
    maps: Tensor<4>,
    centres: Tensor<3>,
    support: Tensor<4>,
    radius: usize,
) -> Result<Tensor<3>> {
    CorrelationVolume::from_shapes(maps.dims(), centres.dims(), support.dims(), radius)?;
    Ok(Tensor::from_dispatch(
        <burn::backend::Dispatch as CorrelationBackend>::correlation_volume(
            maps.into_dispatch(),
            centres.into_dispatch(),
            support.into_dispatch(),
            radius,
        ),
    ))
}

/// The same volume through the plain-Burn formulation (the Flex path) on any device: the baseline the
/// kernel is measured against, and a second path for checks.
pub fn correlation_volume_plain(
    maps: Tensor<4>,
    centres: Tensor<3>,
    support: Tensor<4>,
    radius: usize,
) -> Result<Tensor<3>> {
    CorrelationVolume::from_shapes(maps.dims(), centres.dims(), support.dims(), radius)?;
    Ok(Tensor::from_dispatch(plain_burn::volume::<
        burn::backend::Dispatch,
    >(
        maps.into_dispatch(),
        centres.into_dispatch(),
        support.into_dispatch(),
        radius,
    )))
}
