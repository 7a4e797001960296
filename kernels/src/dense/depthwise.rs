//! The depthwise convolution (one filter per channel, groups = channels) on host slices: one rayon task
//! per (batch item, channel) plane, each output row its bias plus the taps in row-major kernel order, so
//! every value is the same sequence of operations at any thread count and SIMD width. Flex's grouped
//! convolution ran these on a mostly idle second core (5 % of a MobileSAM frame, plus a separate GELU
//! pass over each output).

use std::mem::MaybeUninit;

use multiversion::multiversion;
use rayon::prelude::*;

use super::host_kernel::{ConvGeometry, Epilogue};
use crate::uninit::assume_init;

/// Panics unless the input and weight lengths match the geometry and it is a depthwise one.
fn check_geometry(x: &[f32], g: &ConvGeometry, weight: &[f32]) {
    let (c, k) = (g.inputs, g.kernel);
    assert_eq!(g.outputs, c, "depthwise conv2d: outputs vs channels");
    assert_eq!(
        x.len(),
        g.batch * c * g.height * g.width,
        "depthwise conv2d: input length"
    );
    assert_eq!(weight.len(), c * k * k, "depthwise conv2d: weight length");
    assert!(
        k >= 1 && g.stride >= 1 && k <= g.height.min(g.width) + 2 * g.padding,
        "depthwise conv2d: kernel {k} stride {} on {}×{} padded by {}",
        g.stride,
        g.height,
        g.width,
        g.padding
    );
}

/// The output columns `lo..hi` whose input column `ox · stride + tap − padding` lies inside a row of
/// `width`.
fn valid_columns(tap: usize, g: &ConvGeometry) -> (usize, usize) {
    let lo = g.padding.saturating_sub(tap).div_ceil(g.stride);
    let hi = match (g.width + g.padding).checked_sub(tap + 1) {
        Some(last) => (last / g.stride + 1).min(g.out_width()),
        None => 0,
    };
    (lo.min(hi), hi)
}

/// `out[lo + i] += w · line[start + i · stride]` for `i` in `0..hi − lo`.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn add_tap(
    out: &mut [f32],
    line: &[f32],
    w: f32,
    (lo, hi): (usize, usize),
    stride: usize,
    start: usize,
) {
    if stride == 1 {
        let src = &line[start..start + (hi - lo)];
        for (o, &v) in out[lo..hi].iter_mut().zip(src) {
            *o += w * v;
        }
    } else {
        for (i, o) in out[lo..hi].iter_mut().enumerate() {
            *o += w * line[start + i * stride];
        }
    }
}

/// One output plane of channel `channel` from its input plane.
fn plane(
    input: &[f32],
    g: &ConvGeometry,
    taps: &[f32],
    channel: usize,
    epilogue: &Epilogue<'_>,
    residual: Option<&[f32]>,
    out: &mut [MaybeUninit<f32>],
) {
    let (k, ow) = (g.kernel, g.out_width());
    let bias = epilogue.bias.map_or(0.0, |b| b[channel]);
    let columns: Vec<(usize, usize)> = (0..k).map(|kx| valid_columns(kx, g)).collect();
    for (oy, slots) in out.chunks_exact_mut(ow).enumerate() {
        slots.iter_mut().for_each(|o| {
            o.write(bias);
        });
        // SAFETY: every element of the row was just written.
        let row = unsafe { assume_init(slots) };
        for ky in 0..k {
            let Some(iy) = (oy * g.stride + ky)
                .checked_sub(g.padding)
                .filter(|&iy| iy < g.height)
            else {
                continue;
            };
            let line = &input[iy * g.width..(iy + 1) * g.width];
            for (kx, &range) in columns.iter().enumerate() {
                if range.0 < range.1 {
                    // The input column under output column `lo` (not negative: that is what `lo` is).
                    let start = range.0 * g.stride + kx - g.padding;
                    add_tap(row, line, taps[ky * k + kx], range, g.stride, start);
                }
            }
        }
        let at = oy * ow;
        epilogue.finish_run(row, channel, residual.map(|r| &r[at..at + ow]));
    }
}

/// The depthwise convolution of `x` (`[batch, channels, height, width]`, `g.inputs == g.outputs`) with
/// `weight` (`[channels, 1, kernel, kernel]`) and the epilogue, as `[batch, channels, out_height,
/// out_width]`.
///
/// # Panics
/// If a slice's length does not match the geometry, the channel counts differ, or the kernel is larger
/// than the padded input.
pub fn depthwise_conv2d(
    x: &[f32],
    g: &ConvGeometry,
    weight: &[f32],
    epilogue: Epilogue<'_>,
) -> Vec<f32> {
    let (c, k) = (g.inputs, g.kernel);
    check_geometry(x, g, weight);
    epilogue.check_lengths(
        c,
        g.batch * c * g.out_height() * g.out_width(),
        "depthwise conv2d",
    );
    let (in_plane, out_plane) = (g.height * g.width, g.out_height() * g.out_width());
    let len = g.batch * c * out_plane;
    let mut out = Vec::with_capacity(len);
    if len == 0 {
        return out;
    }
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(out_plane)
        .enumerate()
        .for_each(|(p, slots)| {
            let channel = p % c;
            let input = &x[p * in_plane..(p + 1) * in_plane];
            let taps = &weight[channel * k * k..(channel + 1) * k * k];
            let residual = epilogue
                .residual
                .map(|r| &r[p * out_plane..(p + 1) * out_plane]);
            plane(input, g, taps, channel, &epilogue, residual, slots);
        });
    // SAFETY: the planes cover all `len` slots and each task wrote every row of its own.
    unsafe { out.set_len(len) };
    out
}

/// `out[ox] += w · line[ox · stride + start]` per channel over output pixels `lo..hi` of a channels-last
/// row (`channels` values per pixel, `w` one factor per channel).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn add_tap_channels_last(
    out: &mut [f32],
    line: &[f32],
    w: &[f32],
    (lo, hi): (usize, usize),
    stride: usize,
    start: usize,
) {
    let c = w.len();
    for (i, pixel) in out[lo * c..hi * c].chunks_exact_mut(c).enumerate() {
        let src = &line[(start + i * stride) * c..][..c];
        for ((o, &v), &w) in pixel.iter_mut().zip(src).zip(w) {
            *o += w * v;
        }
    }
}

/// The depthwise convolution of a channels-last `x` (`[batch, height, width, channels]`: a ViT's tokens
/// seen as a map) with `weight` (`[channels, 1, kernel, kernel]`) and the epilogue (a residual laid out
/// as the output), as `[batch, out_height, out_width, channels]`: the same sums, tap for tap, as
/// [`depthwise_conv2d`], without transposing the tokens to planes and back. One task per output row.
///
/// # Panics
/// As [`depthwise_conv2d`].
pub fn depthwise_conv2d_channels_last(
    x: &[f32],
    g: &ConvGeometry,
    weight: &[f32],
    epilogue: Epilogue<'_>,
) -> Vec<f32> {
    let (c, k, ow) = (g.inputs, g.kernel, g.out_width());
    check_geometry(x, g, weight);
    let len = g.batch * g.out_height() * ow * c;
    epilogue.check_lengths(c, len, "depthwise conv2d");
    let mut out = Vec::with_capacity(len);
    if len == 0 {
        return out;
    }
    // Tap-major weights: each tap's factors for all channels side by side.
    let taps: Vec<f32> = (0..k * k)
        .flat_map(|t| (0..c).map(move |ch| weight[ch * k * k + t]))
        .collect();
    let columns: Vec<(usize, usize)> = (0..k).map(|kx| valid_columns(kx, g)).collect();
    let image = g.height * g.width * c;
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(ow * c)
        .enumerate()
        .for_each(|(r, slots)| {
            let (item, oy) = (r / g.out_height(), r % g.out_height());
            match epilogue.bias {
                Some(b) => slots.chunks_exact_mut(c).for_each(|pixel| {
                    pixel.iter_mut().zip(b).for_each(|(o, &b)| {
                        o.write(b);
                    })
                }),
                None => slots.iter_mut().for_each(|o| {
                    o.write(0.0);
                }),
            }
            // SAFETY: every element of the row was just written.
            let row = unsafe { assume_init(slots) };
            let input = &x[item * image..(item + 1) * image];
            for ky in 0..k {
                let Some(iy) = (oy * g.stride + ky)
                    .checked_sub(g.padding)
                    .filter(|&iy| iy < g.height)
                else {
                    continue;
                };
                let line = &input[iy * g.width * c..(iy + 1) * g.width * c];
                for (kx, &range) in columns.iter().enumerate() {
                    if range.0 < range.1 {
                        let start = range.0 * g.stride + kx - g.padding;
                        let w = &taps[(ky * k + kx) * c..(ky * k + kx + 1) * c];
                        add_tap_channels_last(row, line, w, range, g.stride, start);
                    }
                }
            }
            if !epilogue.is_plain() {
                let at = r * ow * c;
                for (p, pixel) in row.chunks_exact_mut(c).enumerate() {
                    let residual = epilogue.residual.map(|v| &v[at + p * c..at + (p + 1) * c]);
                    epilogue.finish_row(pixel, residual);
                }
            }
        });
    // SAFETY: the rows cover all `len` slots and each task wrote every element of its own.
    unsafe { out.set_len(len) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::host_test_inputs::{erf_f64, in_pool, pseudo_random};

    /// The depthwise convolution in f64 from its definition, then the epilogue: each value and a bound
    /// on its f32 rounding (2⁻²⁰ of the summed magnitudes, times GELU's largest slope when it applies).
    fn reference(x: &[f32], g: &ConvGeometry, w: &[f32], e: &Epilogue<'_>) -> Vec<(f64, f64)> {
        let (k, oh, ow) = (g.kernel, g.out_height(), g.out_width());
        let mut out = Vec::new();
        for b in 0..g.batch {
            for c in 0..g.inputs {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut sum = e.bias.map_or(0.0, |v| v[c] as f64);
                        let mut magnitude = sum.abs();
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * g.stride + ky) as isize - g.padding as isize;
                                let ix = (ox * g.stride + kx) as isize - g.padding as isize;
                                if iy < 0
                                    || ix < 0
                                    || iy >= g.height as isize
                                    || ix >= g.width as isize
                                {
                                    continue;
                                }
                                let xi = ((b * g.inputs + c) * g.height + iy as usize) * g.width
                                    + ix as usize;
                                let term = x[xi] as f64 * w[(c * k + ky) * k + kx] as f64;
                                sum += term;
                                magnitude += term.abs();
                            }
                        }
                        let s = e.scale.map_or(1.0, |v| v[c] as f64);
                        let i = out.len();
                        let r = e.residual.map_or(0.0, |v| v[i] as f64);
                        let pre = r + s * sum;
                        let bound = (r.abs() + s.abs() * magnitude + 1e-3) / (1u32 << 20) as f64;
                        out.push(if e.gelu {
                            let v = 0.5 * pre * (1.0 + erf_f64(pre / std::f64::consts::SQRT_2));
                            (v, 1.13 * bound + 1e-6 * (1.0 + v.abs()))
                        } else {
                            (pre, bound)
                        });
                    }
                }
            }
        }
        out
    }

    fn geometry(
        (batch, channels, height, width): (usize, usize, usize, usize),
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> ConvGeometry {
        ConvGeometry {
            batch,
            inputs: channels,
            height,
            width,
            outputs: channels,
            kernel,
            stride,
            padding,
        }
    }

    #[test]
    fn depthwise_convolution_matches_its_definition_with_every_epilogue() {
        let geometries = [
            // TinyViT's: 3×3 "same", and stride 2 on odd sizes (the last column and row half covered).
            geometry((2, 5, 13, 17), 3, 1, 1),
            geometry((1, 4, 15, 9), 3, 2, 1),
            // 5×5, stride 3; no padding; padding beyond the kernel's reach; a 1-pixel-wide plane.
            geometry((1, 3, 16, 14), 5, 3, 2),
            geometry((1, 2, 7, 8), 3, 1, 0),
            geometry((1, 2, 3, 4), 3, 1, 2),
            geometry((1, 3, 6, 1), 3, 1, 1),
        ];
        for (i, g) in geometries.iter().enumerate() {
            let seed = 10 * i as u32;
            let n_in = g.batch * g.inputs * g.height * g.width;
            let n_out = g.batch * g.outputs * g.out_height() * g.out_width();
            let x = pseudo_random(n_in, seed, -2.0, 2.0);
            let w = pseudo_random(g.inputs * g.kernel * g.kernel, seed + 1, -1.0, 1.0);
            let b = pseudo_random(g.inputs, seed + 2, -1.0, 1.0);
            let s = pseudo_random(g.inputs, seed + 3, -2.0, 2.0);
            let r = pseudo_random(n_out, seed + 4, -3.0, 3.0);
            let epilogues = [
                Epilogue::default(),
                Epilogue {
                    bias: Some(&b),
                    gelu: true,
                    ..Epilogue::default()
                },
                Epilogue {
                    bias: Some(&b),
                    scale: Some(&s),
                    residual: Some(&r),
                    gelu: true,
                },
            ];
            for (j, e) in epilogues.iter().enumerate() {
                let got = depthwise_conv2d(&x, g, &w, *e);
                let want = reference(&x, g, &w, e);
                assert_eq!(got.len(), want.len(), "{g:?}: length");
                for (at, (&v, &(w, bound))) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (v as f64 - w).abs() <= bound,
                        "{g:?} epilogue {j} [{at}]: {v} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn depthwise_bytes_do_not_depend_on_the_thread_count() {
        let g = geometry((2, 24, 33, 41), 3, 1, 1);
        let x = pseudo_random(g.batch * g.inputs * g.height * g.width, 1, -2.0, 2.0);
        let w = pseudo_random(g.inputs * 9, 2, -1.0, 1.0);
        let b = pseudo_random(g.inputs, 3, -1.0, 1.0);
        let e = Epilogue {
            bias: Some(&b),
            gelu: true,
            ..Epilogue::default()
        };
        let one = in_pool(1, || depthwise_conv2d(&x, &g, &w, e));
        for threads in [2, 3] {
            let many = in_pool(threads, || depthwise_conv2d(&x, &g, &w, e));
            assert!(one
                .iter()
                .zip(&many)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    /// `[b, c, h, w]` values as `[b, h, w, c]`.
    fn to_channels_last(x: &[f32], (b, c, h, w): (usize, usize, usize, usize)) -> Vec<f32> {
        let mut out = vec![0f32; x.len()];
        for i in 0..b {
            for ch in 0..c {
                for p in 0..h * w {
                    out[(i * h * w + p) * c + ch] = x[(i * c + ch) * h * w + p];
                }
            }
        }
        out
    }

    #[test]
    fn channels_last_gives_the_planar_kernels_bits_transposed() {
        for g in [
            geometry((2, 5, 13, 17), 3, 1, 1),
            geometry((1, 4, 15, 9), 3, 2, 1),
            geometry((1, 3, 16, 14), 5, 3, 2),
            geometry((1, 2, 3, 4), 3, 1, 2),
        ] {
            let (oh, ow) = (g.out_height(), g.out_width());
            let x = pseudo_random(g.batch * g.inputs * g.height * g.width, 7, -2.0, 2.0);
            let w = pseudo_random(g.inputs * g.kernel * g.kernel, 8, -1.0, 1.0);
            let b = pseudo_random(g.inputs, 9, -1.0, 1.0);
            let s = pseudo_random(g.inputs, 10, -2.0, 2.0);
            let r = pseudo_random(g.batch * g.inputs * oh * ow, 11, -3.0, 3.0);
            let planar = Epilogue {
                bias: Some(&b),
                scale: Some(&s),
                residual: Some(&r),
                gelu: true,
            };
            let want = depthwise_conv2d(&x, &g, &w, planar);
            let out_dims = (g.batch, g.inputs, oh, ow);
            let r_last = to_channels_last(&r, out_dims);
            let last = Epilogue {
                residual: Some(&r_last),
                ..planar
            };
            let x_last = to_channels_last(&x, (g.batch, g.inputs, g.height, g.width));
            let got = depthwise_conv2d_channels_last(&x_last, &g, &w, last);
            let want = to_channels_last(&want, out_dims);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{g:?}"
            );
        }
    }
}
