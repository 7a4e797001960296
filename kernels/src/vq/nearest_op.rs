//! The VQ nearest-code search as a Burn op (backend extension): the WGSL kernel on the cubecl backend
//! (`cube_launch.rs`), plain Burn ops on Flex (`plain_burn.rs`). Not differentiable itself — an argmin —
//! so under Autodiff it runs on the inner values; training composes the straight-through estimator and the
//! losses around it with ordinary Burn ops (see the trainer's LWVQ).

use burn::backend::autodiff::{checkpoint::strategy::CheckpointStrategy, Autodiff};
use burn::backend::{
    backend_extension,
    tensor::{FloatTensor, IntTensor},
    AutodiffBackend, Backend,
};
use burn::tensor::{Int, Tensor};

use super::nearest::{KERNEL, MAX_DIM};
use crate::error::{KernelError, Result};

/// z `[G·N, D]`, codebook `[G·K, D]` (f32; G `groups` of N rows and K codes, each group's rows matched
/// against its own codes only) → (indices `[G·N]` within each group's codes, quantised rows `[G·N, D]`,
/// squared error `[G·N]`, distances `[G·N, K]` when asked for, else `[1, 1]`).
#[backend_extension(Cube, Flex, Autodiff)]
pub trait VqBackend: Backend {
    fn vq_nearest_code(
        z: FloatTensor<Self>,
        codebook: FloatTensor<Self>,
        groups: usize,
        with_distances: bool,
    ) -> (
        IntTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    );
}

impl<B: Backend + VqBackend, C: CheckpointStrategy> VqBackend for Autodiff<B, C> {
    fn vq_nearest_code(
        z: FloatTensor<Self>,
        codebook: FloatTensor<Self>,
        groups: usize,
        with_distances: bool,
    ) -> (
        IntTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        let (indices, quantized, error, distances) = B::vq_nearest_code(
            z.into_primitive(),
            codebook.into_primitive(),
            groups,
            with_distances,
        );
        (
            Self::int_from_inner(indices),
            Self::from_inner(quantized),
            Self::from_inner(error),
            Self::from_inner(distances),
        )
    }
}

/// The assignment of every row, as tensors on the input's device (detached from any autodiff graph).
#[derive(Debug, Clone)]
pub struct NearestCodes {
    pub indices: Tensor<1, Int>,
    pub quantized: Tensor<2>,
    pub squared_error: Tensor<1>,
    pub distances: Option<Tensor<2>>,
}

/// Nearest code of every row of `z` (squared L2 via ‖z‖² − 2 z·e + ‖e‖², lowest index on ties).
pub fn nearest_codes(
    z: Tensor<2>,
    codebook: Tensor<2>,
    with_distances: bool,
) -> Result<NearestCodes> {
    let ([n, d], [k, dc]) = (z.dims(), codebook.dims());
    nearest_codes_grouped(
        z.reshape([1, n, d]),
        codebook.reshape([1, k, dc]),
        with_distances,
    )
}

/// [`nearest_codes`] for G independent problems in one dispatch: z `[G, N, D]` against codebooks
/// `[G, K, D]`, group g's rows against codebook g only. Results are flattened group-major (`[G·N]`,
/// `[G·N, D]`), indices within each group's codebook; each group's are what [`nearest_codes`] gives it.
pub fn nearest_codes_grouped(
    z: Tensor<3>,
    codebooks: Tensor<3>,
    with_distances: bool,
) -> Result<NearestCodes> {
    let ([g, n, d], [gc, k, dc]) = (z.dims(), codebooks.dims());
    if g == 0 || n == 0 || k == 0 || d == 0 {
        return Err(KernelError::invalid(KERNEL, "empty input or codebook"));
    }
    if g != gc {
        return Err(KernelError::invalid(
            KERNEL,
            format!("{g} groups of rows but {gc} codebooks"),
        ));
    }
    if d != dc {
        return Err(KernelError::invalid(
            KERNEL,
            format!("z has dimension {d}, the codebook {dc}"),
        ));
    }
    if d > MAX_DIM {
        return Err(KernelError::invalid(
            KERNEL,
            format!("dimension {d} exceeds {MAX_DIM}"),
        ));
    }
    let (indices, quantized, squared_error, distances) =
        <burn::backend::Dispatch as VqBackend>::vq_nearest_code(
            z.reshape([g * n, d]).into_dispatch(),
            codebooks.reshape([g * k, d]).into_dispatch(),
            g,
            with_distances,
        );
    Ok(NearestCodes {
        indices: Tensor::from_dispatch(indices),
        quantized: Tensor::from_dispatch(quantized),
        squared_error: Tensor::from_dispatch(squared_error),
        distances: with_distances.then(|| Tensor::from_dispatch(distances)),
    })
}
