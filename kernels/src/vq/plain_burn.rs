//! The nearest-code op in plain Burn primitive ops, for backends without our kernel (Flex): the same norm
//! expansion, Burn's argmin (first minimum, i.e. lowest index on ties) and a row gather.

use burn::backend::{
    get_or_init_device_settings,
    tensor::{FloatTensor, IntTensor},
    Backend, Flex, Shape, TensorMetadata,
};
use burn::tensor::Slice;

use super::nearest_op::VqBackend;

pub(crate) fn nearest<B: Backend>(
    z: FloatTensor<B>,
    codebook: FloatTensor<B>,
    with_distances: bool,
) -> (IntTensor<B>, FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let n = z.shape()[0];
    let device = z.device();
    let z_norm = B::float_sum_dim(B::float_mul(z.clone(), z.clone()), 1);
    let e_norm = B::float_swap_dims(
        B::float_sum_dim(B::float_mul(codebook.clone(), codebook.clone()), 1),
        0,
        1,
    );
    let dots = B::float_matmul(z.clone(), B::float_swap_dims(codebook.clone(), 0, 1));
    let distances = B::float_add(
        B::float_sub(z_norm, B::float_mul_scalar(dots, 2.0f32.into())),
        e_norm,
    );
    let int_dtype = get_or_init_device_settings::<B>(&device).int_dtype;
    let indices = B::int_reshape(
        B::float_argmin(distances.clone(), 1, int_dtype),
        Shape::new([n]),
    );
    let quantized = B::float_select(codebook, 0, indices.clone());
    let diff = B::float_sub(z, quantized.clone());
    let error = B::float_reshape(
        B::float_sum_dim(B::float_mul(diff.clone(), diff), 1),
        Shape::new([n]),
    );
    let distances = if with_distances {
        distances
    } else {
        B::float_zeros(Shape::new([1, 1]), &device, burn::backend::FloatDType::F32)
    };
    (indices, quantized, error, distances)
}

/// Every group through [`nearest`] in turn (rows and codes sliced), the results concatenated: the same
/// operations on each group as one ungrouped call on it.
pub(crate) fn nearest_grouped<B: Backend>(
    z: FloatTensor<B>,
    codebook: FloatTensor<B>,
    groups: usize,
    with_distances: bool,
) -> (IntTensor<B>, FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    if groups == 1 {
        return nearest::<B>(z, codebook, with_distances);
    }
    let (n, k) = (z.shape()[0] / groups, codebook.shape()[0] / groups);
    let mut parts = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for g in 0..groups {
        let (indices, quantized, error, distances) = nearest::<B>(
            B::float_slice(z.clone(), &[Slice::from(g * n..(g + 1) * n)]),
            B::float_slice(codebook.clone(), &[Slice::from(g * k..(g + 1) * k)]),
            with_distances,
        );
        parts.0.push(indices);
        parts.1.push(quantized);
        parts.2.push(error);
        parts.3.push(distances);
    }
    let distances = if with_distances {
        B::float_cat(parts.3, 0)
    } else {
        parts.3.swap_remove(0)
    };
    (
        B::int_cat(parts.0, 0),
        B::float_cat(parts.1, 0),
        B::float_cat(parts.2, 0),
        distances,
    )
}

impl VqBackend for Flex {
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
        nearest_grouped::<Self>(z, codebook, groups, with_distances)
    }
}
