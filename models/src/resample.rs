//! `F.interpolate` as PyTorch computes it, for the two modes the label models use:
//! bicubic (A = −0.75, align_corners=False, driven by a *scale factor* — DINOv2's position embedding) and
//! bilinear with align_corners=True (the DPT head). Burn's `interpolate` maps coordinates from sizes only,
//! which moves DINOv2's interpolated position embedding by 5–13 %.
//!
//! Both are separable: taps and weights are computed on the host in f32 with PyTorch's formulas
//! (`area_pixel_compute_source_index`, `guard_index_and_lambda`, the cubic convolution coefficients),
//! then applied as gathers along the width and then the height.

use burn::prelude::*;

/// Per output position along one axis: source indices and weights (`taps` of each).
#[derive(Debug, Clone, PartialEq)]
pub struct AxisTaps {
    pub taps: usize,
    /// `[output][tap]`, flattened.
    pub index: Vec<usize>,
    pub weight: Vec<f32>,
}

impl AxisTaps {
    pub fn outputs(&self) -> usize {
        self.index.len() / self.taps
    }
}

const CUBIC_A: f32 = -0.75;

fn cubic_near(x: f32) -> f32 {
    ((CUBIC_A + 2.0) * x - (CUBIC_A + 3.0)) * x * x + 1.0
}

fn cubic_far(x: f32) -> f32 {
    ((CUBIC_A * x - 5.0 * CUBIC_A) * x + 8.0 * CUBIC_A) * x - 4.0 * CUBIC_A
}

/// `guard_index_and_lambda`: the integer part (clamped to the last input) and the clamped fraction.
fn floor_and_fraction(real: f32, input: usize) -> (i64, f32) {
    let index = (real.floor() as i64).min(input as i64 - 1);
    let lambda = (real - index as f32).clamp(0.0, 1.0);
    (index, lambda)
}

/// Bicubic taps for `output = floor(input · scale_factor)` outputs when PyTorch is given `scale_factor`:
/// the source coordinate is `(dst + 0.5) / scale_factor − 0.5` with `1 / scale_factor` rounded to f32.
pub fn bicubic_taps(input: usize, output: usize, scale_factor: f64) -> AxisTaps {
    let scale = (1.0 / scale_factor) as f32;
    let mut index = Vec::with_capacity(output * 4);
    let mut weight = Vec::with_capacity(output * 4);
    for dst in 0..output {
        let real = scale * (dst as f32 + 0.5) - 0.5;
        let (base, t) = floor_and_fraction(real, input);
        let w = [
            cubic_far(t + 1.0),
            cubic_near(t),
            cubic_near(1.0 - t),
            cubic_far(2.0 - t),
        ];
        for (j, wj) in w.into_iter().enumerate() {
            let src = (base - 1 + j as i64).clamp(0, input as i64 - 1) as usize;
            index.push(src);
            weight.push(wj);
        }
    }
    AxisTaps {
        taps: 4,
        index,
        weight,
    }
}

/// Bilinear taps with align_corners=True: source `dst · (in − 1) / (out − 1)`.
pub fn bilinear_align_corners_taps(input: usize, output: usize) -> AxisTaps {
    let scale = if output > 1 {
        (input as f32 - 1.0) / (output as f32 - 1.0)
    } else {
        0.0
    };
    let mut index = Vec::with_capacity(output * 2);
    let mut weight = Vec::with_capacity(output * 2);
    for dst in 0..output {
        let real = scale * dst as f32;
        let (base, lambda) = floor_and_fraction(real, input);
        let base = base.max(0) as usize;
        let next = if base + 1 < input { base + 1 } else { base };
        index.extend([base, next]);
        weight.extend([1.0 - lambda, lambda]);
    }
    AxisTaps {
        taps: 2,
        index,
        weight,
    }
}

/// Applies `taps` along `axis` (2 = height, 3 = width) of `[B, C, H, W]`.
pub fn resample_axis(x: Tensor<4>, axis: usize, taps: &AxisTaps) -> Tensor<4> {
    let device = x.device();
    let outputs = taps.outputs();
    let mut weight_shape = [1usize; 4];
    weight_shape[axis] = outputs;
    let mut acc: Option<Tensor<4>> = None;
    for j in 0..taps.taps {
        let index: Vec<i64> = (0..outputs)
            .map(|o| taps.index[o * taps.taps + j] as i64)
            .collect();
        let weight: Vec<f32> = (0..outputs)
            .map(|o| taps.weight[o * taps.taps + j])
            .collect();
        let index = Tensor::<1, Int>::from_data(TensorData::new(index, [outputs]), &device);
        let weight = Tensor::<4>::from_data(TensorData::new(weight, weight_shape), &device);
        let term = x.clone().select(axis, index) * weight;
        acc = Some(match acc {
            None => term,
            Some(sum) => sum + term,
        });
    }
    acc.unwrap_or(x)
}

/// `F.interpolate(x, size=(h, w), mode="bilinear", align_corners=True)`.
pub fn bilinear_align_corners(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let x = resample_axis(x, 3, &bilinear_align_corners_taps(w, width));
    resample_axis(x, 2, &bilinear_align_corners_taps(h, height))
}

/// `F.interpolate(x, scale_factor=(sh, sw), mode="bicubic", align_corners=False)`; the output size is
/// `floor(in · scale)` as in PyTorch.
pub fn bicubic_scale_factor(x: Tensor<4>, scale_h: f64, scale_w: f64) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let out_h = (h as f64 * scale_h).floor() as usize;
    let out_w = (w as f64 * scale_w).floor() as usize;
    let x = resample_axis(x, 3, &bicubic_taps(w, out_w, scale_w));
    resample_axis(x, 2, &bicubic_taps(h, out_h, scale_h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_weights_sum_to_one_and_interpolate_at_integer_positions() {
        let taps = bicubic_taps(5, 10, 2.0);
        for o in 0..taps.outputs() {
            let sum: f32 = taps.weight[o * 4..o * 4 + 4].iter().sum();
            assert!((sum - 1.0).abs() < 1e-6, "output {o}: weights sum to {sum}");
        }
        // scale 1: every output sits on an input sample, so the weights are (0, 1, 0, 0).
        let identity = bicubic_taps(4, 4, 1.0);
        for o in 0..4 {
            assert_eq!(&identity.weight[o * 4..o * 4 + 4], &[0.0, 1.0, 0.0, 0.0]);
            assert_eq!(identity.index[o * 4 + 1], o);
        }
    }

    #[test]
    fn bilinear_align_corners_hits_both_corners() {
        let taps = bilinear_align_corners_taps(3, 5);
        assert_eq!(taps.index[0], 0);
        assert_eq!(taps.weight[0], 1.0);
        // The last output is exactly the last input.
        let last = taps.outputs() - 1;
        let value = taps.weight[last * 2] * taps.index[last * 2] as f32
            + taps.weight[last * 2 + 1] * taps.index[last * 2 + 1] as f32;
        assert_eq!(value, 2.0);
        // Midpoint between samples 0 and 1 (dst 1 of 5 maps to 0.5).
        assert_eq!(taps.index[2..4], [0, 1]);
        assert_eq!(taps.weight[2..4], [0.5, 0.5]);
    }
}
