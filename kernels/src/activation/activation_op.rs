//! Softmax over the last axis and the exact GELU as a Burn op (backend extension). On Flex (label-model
//! inference on the CPU) they run the vectorised host kernels; on the cubecl backend and under Autodiff
//! they are Burn's own ops, so training and the GPU path keep their graphs and kernels.

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::wgpu::CubeBackend;
use burn::backend::{backend_extension, tensor::FloatTensor, Backend, TensorMetadata};
use burn::tensor::Tensor;

#[backend_extension(Cube, Flex, Autodiff)]
pub trait ActivationBackend: Backend {
    /// Softmax over the last axis. By default Burn's own (the cubecl backend, Autodiff).
    fn softmax_last(x: FloatTensor<Self>) -> FloatTensor<Self> {
        burn_softmax_last::<Self>(x)
    }
    /// x · (1 + erf(x / √2)) / 2. By default Burn's own GELU.
    fn gelu_exact(x: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::gelu(x)
    }
}

/// Burn's own softmax over the last axis (the cubecl and Autodiff path, and Flex's for non-f32 tensors).
pub(super) fn burn_softmax_last<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
    let axis = x.shape().num_dims().saturating_sub(1);
    B::softmax(x, axis)
}

impl ActivationBackend for CubeBackend {}

impl<B: Backend + ActivationBackend, C: CheckpointStrategy> ActivationBackend for Autodiff<B, C> {}

/// Softmax over the last axis of `x`, on its device.
pub fn softmax_last<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(
        <burn::backend::Dispatch as ActivationBackend>::softmax_last(x.into_dispatch()),
    )
}

/// PyTorch's exact (erf) GELU, on `x`'s device.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<burn::backend::Dispatch as ActivationBackend>::gelu_exact(
        x.into_dispatch(),
    ))
}
