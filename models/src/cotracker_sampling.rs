//! CoTracker3's sampling and encoding helpers: bilinear sampling with border padding (the reference's
//! `bilinear_sampler` over `grid_sample`), support patches, per-pixel L2 normalisation, 2 × 2 average
//! pooling, and the sin/cos encoding of motion.

use burn::prelude::*;
use deltavla_kernels::correlation::support_offsets;

/// Frequencies of the motion encoding: `2^0 … 2^(POSENC_DEGREES − 1)`.
pub(crate) const POSENC_DEGREES: usize = 10;

/// Bilinear samples of `maps` `[M, C, H, W]` at `points` `[M, P, 2]` (x, y in pixels; align_corners=True;
/// coordinates clamped to the border, as `grid_sample` with border padding) → `[M, P, C]`.
pub(crate) fn sample_border(maps: Tensor<4>, points: Tensor<3>) -> Tensor<3> {
    let [m, c, h, w] = maps.dims();
    let p = points.dims()[1];
    let x = points
        .clone()
        .slice_dim(2, 0..1)
        .reshape([m, p])
        .clamp(0.0, (w - 1) as f32);
    let y = points
        .slice_dim(2, 1..2)
        .reshape([m, p])
        .clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (x.clone().floor(), y.clone().floor());
    let (fx, fy) = (
        (x - x0.clone()).reshape([m, 1, p]),
        (y - y0.clone()).reshape([m, 1, p]),
    );
    let (x0, y0) = (x0.int(), y0.int());
    let x1 = x0.clone().add_scalar(1).clamp_max((w - 1) as i32);
    let y1 = y0.clone().add_scalar(1).clamp_max((h - 1) as i32);
    let flat = maps.reshape([m, c, h * w]);
    let at = |yi: Tensor<2, Int>, xi: Tensor<2, Int>| -> Tensor<3> {
        let index = (yi.mul_scalar(w as i32) + xi)
            .reshape([m, 1, p])
            .expand([m, c, p]);
        flat.clone().gather(2, index)
    };
    let (gx, gy) = (fx.clone().neg() + 1.0, fy.clone().neg() + 1.0);
    let sampled = at(y0.clone(), x0.clone()) * gx.clone() * gy.clone()
        + at(y0, x1.clone()) * fx.clone() * gy
        + at(y1.clone(), x0) * gx * fy.clone()
        + at(y1, x1) * fx * fy;
    sampled.swap_dims(1, 2)
}

/// `[M, P, 2]` centres → `[M, P·(2r+1)², 2]` patch points around each centre, in the correlation op's
/// offset order (x offset first).
pub(crate) fn patch_points(centres: Tensor<3>, radius: usize) -> Tensor<3> {
    let [m, p, _] = centres.dims();
    let offsets = support_offsets(radius);
    let r2 = offsets.len();
    let offsets = Tensor::<3>::from_data(
        TensorData::new(offsets.concat(), [1, r2, 2]),
        &centres.device(),
    );
    (centres.reshape([m, p, 1, 2]) + offsets.unsqueeze::<4>()).reshape([m, p * r2, 2])
}

/// Per-pixel L2 normalisation over channels of `[M, C, H, W]` (norms below 1e-6 are taken as 1e-6).
pub(crate) fn normalise_channels(x: Tensor<4>) -> Tensor<4> {
    let norm = x.clone().powi_scalar(2).sum_dim(1).clamp_min(1e-12).sqrt();
    x / norm
}

/// 2 × 2 average pooling with stride 2 (`F.avg_pool2d(x, 2, stride=2)`: an odd last row or column is dropped).
pub(crate) fn average_pool2(x: Tensor<4>) -> Tensor<4> {
    let [m, c, h, w] = x.dims();
    let (h2, w2) = (h / 2, w / 2);
    x.slice([0..m, 0..c, 0..2 * h2, 0..2 * w2])
        .reshape([m, c, h2, 2, w2, 2])
        .mean_dim(5)
        .mean_dim(3)
        .reshape([m, c, h2, w2])
}

/// `posenc(x, 0, POSENC_DEGREES)` of the last axis (4 values): `[x, sin(x·2^s), sin(x·2^s + π/2)]`, the
/// scaled copies ordered scale-major.
pub(crate) fn motion_encoding(x: Tensor<4>) -> Tensor<4> {
    let d = x.dims()[3];
    let scales: Vec<f32> = (0..POSENC_DEGREES)
        .flat_map(|s| std::iter::repeat_n((1u32 << s) as f32, d))
        .collect();
    let scales = Tensor::<1>::from_data(TensorData::new(scales, [POSENC_DEGREES * d]), &x.device())
        .reshape([1, 1, 1, POSENC_DEGREES * d]);
    let scaled = x.clone().repeat_dim(3, POSENC_DEGREES) * scales;
    let shifted = scaled.clone() + std::f32::consts::FRAC_PI_2;
    Tensor::cat(vec![x, scaled.sin(), shifted.sin()], 3)
}
