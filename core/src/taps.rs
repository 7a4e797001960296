//! Per-axis resampling tables: for every output index along one axis, which input indices it reads and with
//! which weights. Separable resizes are fully described by one table per axis.
//!
//! The tables are computed on the host, in the same arithmetic (float widths, rounding) as the library being
//! reproduced; the GPU kernels and the CPU references then only gather and sum. That is what makes bit-exact
//! agreement with OpenCV's coefficients and Pillow's fixed-point weights possible on a GPU without f64.

/// `taps` (index, weight) pairs for each of `output_len` outputs, stored row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisTaps<W> {
    pub input_len: usize,
    pub output_len: usize,
    pub taps: usize,
    pub index: Vec<u32>,
    pub weight: Vec<W>,
}

impl<W: Copy> AxisTaps<W> {
    /// The (index, weight) pairs of output `o`.
    pub fn row(&self, o: usize) -> impl Iterator<Item = (usize, W)> + '_ {
        let start = o * self.taps;
        self.index[start..start + self.taps]
            .iter()
            .zip(&self.weight[start..start + self.taps])
            .map(|(&i, &w)| (i as usize, w))
    }
}

fn clamp_index(i: i64, len: usize) -> u32 {
    i.clamp(0, len as i64 - 1) as u32
}

/// OpenCV `INTER_CUBIC` (Keys kernel, A = −0.75), as `cv::resize` computes its coefficients: the source
/// coordinate `(dst + 0.5) · scale − 0.5` is rounded to f32, the three first weights are evaluated in f32 and the
/// fourth is `1 − w0 − w1 − w2`; taps `floor − 1 … floor + 2` are clamped to the border (BORDER_REPLICATE).
pub fn opencv_cubic(input_len: usize, output_len: usize) -> AxisTaps<f32> {
    const A: f32 = -0.75;
    // OpenCV derives the scale as 1 / (dst / src), in double.
    let scale = 1.0 / (output_len as f64 / input_len as f64);
    cubic_table(input_len, output_len, |o| {
        let coordinate = ((o as f64 + 0.5) * scale - 0.5) as f32;
        let floor = coordinate.floor();
        let x = coordinate - floor;
        let w0 = ((A * (x + 1.0) - 5.0 * A) * (x + 1.0) + 8.0 * A) * (x + 1.0) - 4.0 * A;
        let w1 = ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
        let w2 = ((A + 2.0) * (1.0 - x) - (A + 3.0)) * (1.0 - x) * (1.0 - x) + 1.0;
        let w3 = 1.0 - w0 - w1 - w2;
        (floor as i64, [w0, w1, w2, w3])
    })
}

/// A four-tap table: output `o` reads inputs `base − 1 … base + 2` (clamped to the border) with the weights
/// `taps_of(o)` returns along with `base`.
fn cubic_table(
    input_len: usize,
    output_len: usize,
    taps_of: impl Fn(usize) -> (i64, [f32; 4]),
) -> AxisTaps<f32> {
    let mut index = Vec::with_capacity(output_len * 4);
    let mut weight = Vec::with_capacity(output_len * 4);
    for o in 0..output_len {
        let (base, weights) = taps_of(o);
        for (k, w) in weights.into_iter().enumerate() {
            index.push(clamp_index(base - 1 + k as i64, input_len));
            weight.push(w);
        }
    }
    AxisTaps {
        input_len,
        output_len,
        taps: 4,
        index,
        weight,
    }
}

/// PyTorch `F.interpolate(mode="bilinear", align_corners=True)` along one axis: source `dst · (in−1)/(out−1)` in
/// f32, two taps `floor` and `floor + 1` (the latter clamped), weights `1 − λ` and `λ`.
pub fn align_corners_linear(input_len: usize, output_len: usize) -> AxisTaps<f32> {
    let scale = if output_len > 1 {
        (input_len as f32 - 1.0) / (output_len as f32 - 1.0)
    } else {
        0.0
    };
    linear_table(input_len, output_len, |o| scale * o as f32)
}

/// A two-tap table: output `o` reads `floor(s)` and `floor(s) + 1` (clamped to the border) with weights
/// `1 − λ` and `λ`, where `s = source_of(o)` and λ its fraction (PyTorch's `guard_index_and_lambda`).
fn linear_table(
    input_len: usize,
    output_len: usize,
    source_of: impl Fn(usize) -> f32,
) -> AxisTaps<f32> {
    let mut index = Vec::with_capacity(output_len * 2);
    let mut weight = Vec::with_capacity(output_len * 2);
    for o in 0..output_len {
        let source = source_of(o);
        let floor = (source.floor() as i64).clamp(0, input_len as i64 - 1);
        let lambda = (source - floor as f32).clamp(0.0, 1.0);
        index.push(clamp_index(floor, input_len));
        index.push(clamp_index(floor + 1, input_len));
        weight.push(1.0 - lambda);
        weight.push(lambda);
    }
    AxisTaps {
        input_len,
        output_len,
        taps: 2,
        index,
        weight,
    }
}

/// Fixed-point precision of Pillow's 8-bit resampler (32 − 8 − 2 bits).
pub const PIL_PRECISION_BITS: u32 = 22;

/// Pillow's `Image.resize(..., BILINEAR)` along one axis for 8-bit images: a triangle filter (support 1).
/// See `pil_table`.
pub fn pil_triangle(input_len: usize, output_len: usize) -> AxisTaps<i32> {
    pil_table(input_len, output_len, 1.0, |x| {
        if x < 1.0 {
            1.0 - x
        } else {
            0.0
        }
    })
}

/// Pillow's `Image.resize(..., BICUBIC)` along one axis for 8-bit images: the cubic convolution kernel with
/// a = −0.5 (support 2). See `pil_table`.
pub fn pil_bicubic(input_len: usize, output_len: usize) -> AxisTaps<i32> {
    const A: f64 = -0.5;
    pil_table(input_len, output_len, 2.0, |x| {
        if x < 1.0 {
            ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
        } else if x < 2.0 {
            (((x - 5.0) * x + 8.0) * x - 4.0) * A
        } else {
            0.0
        }
    })
}

/// Pillow's 8-bit resample table for a filter of `filter_support` evaluated at `|distance|`: the support
/// widens with the downscale factor (antialiasing), window `[int(c − s + 0.5), int(c + s + 0.5))` around
/// `c = (o + 0.5) · in/out`, weights normalised and then quantised to 22-bit fixed point, rounding half away
/// from zero. Rows shorter than the widest are padded with zero weights on the last valid index.
fn pil_table(
    input_len: usize,
    output_len: usize,
    filter_support: f64,
    filter: impl Fn(f64) -> f64,
) -> AxisTaps<i32> {
    let scale = input_len as f64 / output_len as f64;
    let filter_scale = scale.max(1.0);
    let support = filter_support * filter_scale;
    let inverse_filter_scale = 1.0 / filter_scale;
    let taps = (support.ceil() as usize) * 2 + 1;
    let mut index = Vec::with_capacity(output_len * taps);
    let mut weight = Vec::with_capacity(output_len * taps);
    for o in 0..output_len {
        let center = (o as f64 + 0.5) * scale;
        // `as i64` truncates toward zero, as C's (int) cast does.
        let start = ((center - support + 0.5) as i64).max(0) as usize;
        let end = ((center + support + 0.5) as i64).min(input_len as i64) as usize;
        let raw: Vec<f64> = (start..end)
            .map(|i| filter(((i as f64 - center + 0.5) * inverse_filter_scale).abs()))
            .collect();
        let total: f64 = raw.iter().sum();
        for k in 0..taps {
            let (i, w) = match raw.get(k) {
                Some(&w) => {
                    let normalised = if total != 0.0 { w / total } else { w };
                    let fixed = normalised * f64::from(1u32 << PIL_PRECISION_BITS);
                    let rounded = if fixed >= 0.0 {
                        fixed + 0.5
                    } else {
                        fixed - 0.5
                    };
                    (start + k, rounded as i32)
                }
                None => (end.max(1) - 1, 0),
            };
            index.push(i as u32);
            weight.push(w);
        }
    }
    AxisTaps {
        input_len,
        output_len,
        taps,
        index,
        weight,
    }
}

/// PyTorch `F.interpolate(mode="linear" or "bilinear", align_corners=False)` along one axis when it is given
/// an output *size*: source `(dst + 0.5) · (in / out) − 0.5` in f32 with the scale `in / out` rounded to f32,
/// clamped below at 0; taps `floor` and `floor + 1` (the latter clamped), weights `1 − λ` and `λ`.
pub fn pytorch_linear(input_len: usize, output_len: usize) -> AxisTaps<f32> {
    let scale = input_len as f32 / output_len.max(1) as f32;
    linear_table(input_len, output_len, |o| {
        (scale * (o as f32 + 0.5) - 0.5).max(0.0)
    })
}

/// PyTorch `F.interpolate(mode="bicubic", align_corners=False)` along one axis when it is given a *scale
/// factor* (DINOv2's position embedding): `output = floor(input · scale_factor)` outputs, source coordinate
/// `(dst + 0.5) / scale_factor − 0.5` with `1 / scale_factor` rounded to f32 first, the cubic convolution
/// coefficients (A = −0.75) evaluated in f32, taps `floor − 1 … floor + 2` clamped to the border.
pub fn pytorch_bicubic_scale_factor(
    input_len: usize,
    output_len: usize,
    scale_factor: f64,
) -> AxisTaps<f32> {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = (1.0 / scale_factor) as f32;
    cubic_table(input_len, output_len, |o| {
        let source = scale * (o as f32 + 0.5) - 0.5;
        // PyTorch's `guard_index_and_lambda`: the integer part clamped to the last input, the fraction to [0, 1].
        let base = (source.floor() as i64).min(input_len as i64 - 1);
        let t = (source - base as f32).clamp(0.0, 1.0);
        (base, [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_weights_sum_to_one_and_identity_is_exact() {
        let identity = opencv_cubic(10, 10);
        for o in 0..10 {
            let row: Vec<_> = identity.row(o).collect();
            assert_eq!(
                row[1],
                (o, 1.0),
                "identity resize reads its own pixel with weight 1"
            );
            assert_eq!(row[0].1 + row[2].1 + row[3].1, 0.0);
        }
        let down = opencv_cubic(100, 42);
        for o in 0..42 {
            let sum: f32 = down.row(o).map(|(_, w)| w).sum();
            assert!((sum - 1.0).abs() < 1e-6);
        }
        // Borders are clamped, never out of range.
        assert!(down.index.iter().all(|&i| i < 100));
    }

    #[test]
    fn pytorch_cubic_weights_sum_to_one_and_interpolate_at_integer_positions() {
        // Scale factor 1: every output reads its own input with weight 1.
        let identity = pytorch_bicubic_scale_factor(9, 9, 1.0);
        for o in 0..9 {
            let row: Vec<_> = identity.row(o).collect();
            assert_eq!(row[1], (o, 1.0));
        }
        let up = pytorch_bicubic_scale_factor(7, 17, 17.0 / 7.0);
        for o in 0..17 {
            let sum: f32 = up.row(o).map(|(_, w)| w).sum();
            assert!((sum - 1.0).abs() < 1e-5);
        }
        assert!(up.index.iter().all(|&i| i < 7));
    }

    #[test]
    fn pytorch_linear_keeps_the_identity_and_clamps_the_left_border() {
        let identity = pytorch_linear(6, 6);
        for o in 0..6 {
            assert_eq!(identity.row(o).next(), Some((o, 1.0)));
        }
        // 8 → 6: output 0 reads source 0.1667 (between inputs 0 and 1); upsampling 2 → 4 clamps output 0
        // to the first input.
        let down = pytorch_linear(8, 6);
        let first: Vec<_> = down.row(0).collect();
        assert_eq!((first[0].0, first[1].0), (0, 1));
        assert!((first[1].1 - 1.0 / 6.0).abs() < 1e-6);
        let up = pytorch_linear(2, 4);
        assert_eq!(up.row(0).collect::<Vec<_>>(), vec![(0, 1.0), (1, 0.0)]);
        assert_eq!(up.row(3).collect::<Vec<_>>()[0].0, 1);
    }

    #[test]
    fn align_corners_maps_ends_to_ends() {
        let taps = align_corners_linear(37, 64);
        let first: Vec<_> = taps.row(0).collect();
        let last: Vec<_> = taps.row(63).collect();
        assert_eq!(first[0], (0, 1.0));
        assert_eq!(last[0].0, 36);
        assert!((last[0].1 - 1.0).abs() < 1e-5);
    }

    #[test]
    fn pil_weights_are_normalised_fixed_point() {
        for (input, output) in [(83, 64), (27, 43), (1000, 7), (5, 5)] {
            let taps = pil_triangle(input, output);
            for o in 0..output {
                let sum: i64 = taps.row(o).map(|(_, w)| i64::from(w)).sum();
                // Rounding each weight can move the total by at most half a unit per tap.
                assert!(
                    (sum - (1 << PIL_PRECISION_BITS)).abs() <= taps.taps as i64,
                    "{input}->{output} row {o}"
                );
            }
            assert!(taps.index.iter().all(|&i| (i as usize) < input));
        }
    }
}
