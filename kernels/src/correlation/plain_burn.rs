//! The correlation volume in plain Burn primitive ops, on any backend (the baseline the kernels are measured
//! against, and Flex's path for tensors that are not f32): the support
//! points of every query gathered from the feature maps (four taps, `[M, C, N·(2r+1)²]` each), weighted,
//! and multiplied with the queries' patches — the formulation the kernel avoids materialising.

use burn::backend::{
    get_or_init_device_settings, tensor::FloatTensor, tensor::IntTensor, Backend, Scalar, Shape,
    TensorMetadata,
};
use burn::tensor::{Slice, TensorData};

use super::volume::support_offsets;

fn column<B: Backend>(points: FloatTensor<B>, axis: usize, m: usize, p: usize) -> FloatTensor<B> {
    let sliced = B::float_slice(
        points,
        &[
            Slice::from(0..m),
            Slice::from(0..p),
            Slice::from(axis..axis + 1),
        ],
    );
    B::float_reshape(sliced, Shape::new([m, p]))
}

pub(crate) fn volume<B: Backend>(
    maps: FloatTensor<B>,
    centres: FloatTensor<B>,
    support: FloatTensor<B>,
    radius: usize,
) -> FloatTensor<B> {
    let (ms, ss) = (maps.shape(), support.shape());
    let (m, c, h, w) = (ms[0], ms[1], ms[2], ms[3]);
    let (b, n, r2) = (ss[0], ss[1], ss[3]);
    let (t, p) = (m / b, n * r2);
    let device = maps.device();
    let int_dtype = get_or_init_device_settings::<B>(&device).int_dtype;

    let offsets = support_offsets(radius).concat();
    let offsets = B::float_from_data(TensorData::new(offsets, [1, 1, r2, 2]), &device);
    let points = B::float_add(
        B::float_reshape(centres, Shape::new([m, n, 1, 2])),
        B::float_expand(offsets, Shape::new([m, n, r2, 2])),
    );
    let points = B::float_reshape(points, Shape::new([m, p, 2]));
    let x = B::float_clamp(
        column::<B>(points.clone(), 0, m, p),
        0.0.into(),
        ((w - 1) as f32).into(),
    );
    let y = B::float_clamp(
        column::<B>(points, 1, m, p),
        0.0.into(),
        ((h - 1) as f32).into(),
    );
    let (x0, y0) = (B::float_floor(x.clone()), B::float_floor(y.clone()));
    let weight = |v: FloatTensor<B>| B::float_reshape(v, Shape::new([m, 1, p]));
    let fx = weight(B::float_sub(x, x0.clone()));
    let fy = weight(B::float_sub(y, y0.clone()));
    let gx = B::float_add_scalar(B::float_neg(fx.clone()), Scalar::from(1.0f32));
    let gy = B::float_add_scalar(B::float_neg(fy.clone()), Scalar::from(1.0f32));
    let (x0, y0) = (
        B::float_into_int(x0, int_dtype),
        B::float_into_int(y0, int_dtype),
    );
    let x1 = B::int_clamp_max(
        B::int_add_scalar(x0.clone(), Scalar::from(1)),
        Scalar::from(w as i64 - 1),
    );
    let y1 = B::int_clamp_max(
        B::int_add_scalar(y0.clone(), Scalar::from(1)),
        Scalar::from(h as i64 - 1),
    );
    let flat = B::float_reshape(maps, Shape::new([m, c, h * w]));
    let tap = |yi: IntTensor<B>, xi: IntTensor<B>| {
        let index = B::int_add(B::int_mul_scalar(yi, Scalar::from(w as i64)), xi);
        let index = B::int_expand(
            B::int_reshape(index, Shape::new([m, 1, p])),
            Shape::new([m, c, p]),
        );
        B::float_gather(2, flat.clone(), index)
    };
    let product = |a: FloatTensor<B>, u: FloatTensor<B>, v: FloatTensor<B>| {
        B::float_mul(B::float_mul(a, u), v)
    };
    let sampled = B::float_add(
        B::float_add(
            product(tap(y0.clone(), x0.clone()), gx.clone(), gy.clone()),
            product(tap(y0, x1.clone()), fx.clone(), gy),
        ),
        B::float_add(
            product(tap(y1.clone(), x0), gx, fy.clone()),
            product(tap(y1, x1), fx, fy),
        ),
    );
    // [M, C, N·R²] → [B, T, C, N, R²] → [B, N, T, R², C] → [B·N, T·R², C], against [B·N, C, R²].
    let sampled = B::float_reshape(sampled, Shape::new([b, t, c, n, r2]));
    let sampled = B::float_permute(sampled, &[0, 3, 1, 4, 2]);
    let sampled = B::float_reshape(sampled, Shape::new([b * n, t * r2, c]));
    let support = B::float_reshape(support, Shape::new([b * n, c, r2]));
    let dots = B::float_matmul(sampled, support);
    let dots = B::float_reshape(dots, Shape::new([b, n, t, r2 * r2]));
    let dots = B::float_permute(dots, &[0, 2, 1, 3]);
    B::float_reshape(dots, Shape::new([m, n, r2 * r2]))
}
