//! `F.interpolate` as PyTorch computes it, for the two modes the label models use:
//! bicubic (A = −0.75, align_corners=False, driven by a *scale factor* — DINOv2's position embedding) and
//! bilinear with align_corners=True (the DPT head). Burn's `interpolate` maps coordinates from sizes only,
//! which moves DINOv2's interpolated position embedding by 5–13 %.
//!
//! Both are separable: the tap tables come from `deltavla_core::taps` (PyTorch's formulas, in f32), and are
//! applied along the width and then the height by the kernel crate's tap op.

use burn::prelude::*;
use deltavla_core::taps::{align_corners_linear, pytorch_bicubic_scale_factor};
use deltavla_kernels::axis_taps::apply_axis_taps;

/// `F.interpolate(x, size=(h, w), mode="bilinear", align_corners=True)`.
pub fn bilinear_align_corners(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let x = apply_axis_taps(x, 3, &align_corners_linear(w, width));
    apply_axis_taps(x, 2, &align_corners_linear(h, height))
}

/// `F.interpolate(x, scale_factor=(sh, sw), mode="bicubic", align_corners=False)`; the output size is
/// `floor(in · scale)` as in PyTorch.
pub fn bicubic_scale_factor(x: Tensor<4>, scale_h: f64, scale_w: f64) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let out_h = (h as f64 * scale_h).floor() as usize;
    let out_w = (w as f64 * scale_w).floor() as usize;
    let x = apply_axis_taps(x, 3, &pytorch_bicubic_scale_factor(w, out_w, scale_w));
    apply_axis_taps(x, 2, &pytorch_bicubic_scale_factor(h, out_h, scale_h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_align_corners_hits_both_corners() {
        let taps = align_corners_linear(3, 5);
        assert_eq!(taps.index[0], 0);
        assert_eq!(taps.weight[0], 1.0);
        // The last output is exactly the last input.
        let last = taps.output_len - 1;
        let value = taps.weight[last * 2] * taps.index[last * 2] as f32
            + taps.weight[last * 2 + 1] * taps.index[last * 2 + 1] as f32;
        assert_eq!(value, 2.0);
        // Midpoint between samples 0 and 1 (dst 1 of 5 maps to 0.5).
        assert_eq!(taps.index[2..4], [0, 1]);
        assert_eq!(taps.weight[2..4], [0.5, 0.5]);
    }
}
