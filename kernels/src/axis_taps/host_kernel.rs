//! The tap sum on host slices: `x` seen as `[outer, input_len, inner]`, every `(outer, output)` row
//! computed by one task in tap order (the plain path's order, so the bits agree), outer rows in parallel.

use deltavla_core::taps::AxisTaps;
use rayon::prelude::*;

/// `x` as `[outer, taps.input_len, inner]` → `[outer, taps.output_len, inner]`.
pub fn apply(x: &[f32], inner: usize, taps: &AxisTaps<f32>) -> Vec<f32> {
    let (input_len, output_len) = (taps.input_len, taps.output_len);
    let outer = x.len() / (input_len * inner).max(1);
    let mut out = vec![0f32; outer * output_len * inner];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(output_len * inner)
        .zip(x.par_chunks(input_len * inner))
        .for_each(|(dst, src)| {
            for (o, dst_row) in dst.chunks_exact_mut(inner).enumerate() {
                for (t, (i, w)) in taps.row(o).enumerate() {
                    let src_row = &src[i * inner..(i + 1) * inner];
                    if t == 0 {
                        dst_row
                            .iter_mut()
                            .zip(src_row)
                            .for_each(|(d, &s)| *d = s * w);
                    } else {
                        dst_row
                            .iter_mut()
                            .zip(src_row)
                            .for_each(|(d, &s)| *d += s * w);
                    }
                }
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use burn::backend::{ops::FloatTensorOps, Flex, TensorMetadata};
    use burn::tensor::TensorData;
    use deltavla_core::taps::{align_corners_linear, pytorch_bicubic_scale_factor};

    use super::super::op::AxisTapsBackend;
    use super::super::plain_burn;

    /// The host pass and the plain-Burn gathers (Burn's own select, mul and add) give the same bits, for
    /// both axes, two- and four-tap tables, up- and downsampling.
    #[test]
    fn the_host_pass_equals_plain_burn_bit_for_bit() {
        let device = Default::default();
        let (b, c, h, w) = (2, 3, 7, 11);
        let values: Vec<f32> = (0..b * c * h * w)
            .map(|i| ((i * 7919) % 1000) as f32 / 37.0 - 13.0)
            .collect();
        let x = || Flex::float_from_data(TensorData::new(values.clone(), [b, c, h, w]), &device);
        let cases = [
            (3, align_corners_linear(w, 23)),
            (2, align_corners_linear(h, 4)),
            (3, pytorch_bicubic_scale_factor(w, 16, 16.0 / 11.0)),
            (2, pytorch_bicubic_scale_factor(h, 5, 5.0 / 7.0)),
        ];
        for (axis, taps) in cases {
            let host = Flex::apply_axis_taps(x(), axis, taps.clone());
            let plain = plain_burn::apply::<Flex>(x(), axis, &taps);
            assert_eq!(host.shape(), plain.shape());
            let (host, plain) = (host.to_contiguous(), plain.to_contiguous());
            let bits = |t: &[f32]| t.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                host.as_slice::<f32>().map(bits),
                plain.as_slice::<f32>().map(bits),
                "axis {axis}"
            );
        }
    }
}
