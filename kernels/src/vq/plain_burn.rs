//! The nearest-code op in plain Burn primitive ops, for backends without our kernel (Flex): the same norm
//! expansion, Burn's argmin (first minimum, i.e. lowest index on ties) and a row gather.

use burn::backend::{
    get_or_init_device_settings,
    tensor::{FloatTensor, IntTensor},
    Backend, Flex, Shape, TensorMetadata,
};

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

impl VqBackend for Flex {
    fn vq_nearest_code(
        z: FloatTensor<Self>,
        codebook: FloatTensor<Self>,
        with_distances: bool,
    ) -> (
        IntTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        nearest::<Self>(z, codebook, with_distances)
    }
}
