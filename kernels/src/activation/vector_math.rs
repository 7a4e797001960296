//! Branch-free `exp` and `erf` for f32 that the compiler can vectorise (libm's are scalar calls, which is
//! what made Flex's softmax and GELU slow: 16 % of Depth-Anything's time was scalar `expf`).
//!
//! Both are written with plain multiplies and adds only (no `mul_add`): Rust never contracts them into
//! fused multiply-adds, so the SSE, AVX2 and AVX-512 builds of the same loop give the same bits.

/// Inputs above this are clamped to it (e^88.3 ≈ 2.2e38): its power of two, 2¹²⁷, is the largest f32 has.
const EXP_HI: f32 = 88.3;
/// Below this `exp` is under f32's smallest normal number; the result is flushed to zero.
const EXP_LO: f32 = -87.336_55;
const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in two (Cody and Waite): the high part has few mantissa bits, so `n * LN2_HI` is exact.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// 1.5 · 2²³: adding it rounds an f32 below 2²² in magnitude to the nearest integer (ties to even), which
/// then sits in the low mantissa bits.
const ROUNDER: f32 = 12_582_912.0;
/// Cephes' minimax coefficients of (eʳ − 1 − r) / r² on |r| ≤ ln2 / 2, highest degree first.
const EXP_POLY: [f32; 6] = [
    1.987_569_1e-4,
    1.398_199_9e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5,
];

/// eˣ within 2 ulp of the exact value for normal results; 0 below [`EXP_LO`], NaN for NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // Comparisons rather than min/max so that a NaN input stays NaN.
    let clamped = if x > EXP_HI { EXP_HI } else { x };
    let shifted = clamped * LOG2_E + ROUNDER;
    let n = shifted - ROUNDER;
    let r = (clamped - n * LN2_HI) - n * LN2_LO;
    let mut p = EXP_POLY[0];
    for c in &EXP_POLY[1..] {
        p = p * r + c;
    }
    let e_r = (p * (r * r) + r) + 1.0;
    // 2ⁿ from n's bits in `shifted` (its low mantissa bits hold n + 2²² + 2²³ offset by the exponent).
    let biased = shifted
        .to_bits()
        .wrapping_sub(ROUNDER.to_bits())
        .wrapping_add(127);
    let scale = f32::from_bits(biased << 23);
    let y = e_r * scale;
    if x < EXP_LO {
        0.0
    } else {
        y
    }
}

/// Beyond this |x|, erf(x) is ±1 to f32 precision (1 − erf(3.92) ≈ 5e-8), so the input is clamped to it.
const ERF_CLAMP: f32 = 3.92;
/// erf(x) ≈ x · P(x²) / Q(x²) on |x| ≤ [`ERF_CLAMP`]: a rational fit made for this file (a weighted least-
/// squares fit in f64 at 6,000 Chebyshev points, iterated towards the minimax error; 4e-8 in exact
/// arithmetic, 4e-7 once rounded to f32). Lowest degree first.
const ERF_P: [f32; 6] = [
    // The fit's leading coefficient is erf′(0) = 2/√π to within an f32 ulp; the constant itself.
    std::f32::consts::FRAC_2_SQRT_PI,
    0.186_456_44,
    0.052_290_79,
    0.003_615_974_2,
    0.000_284_903_68,
    2.123_278_6e-6,
];
const ERF_Q: [f32; 6] = [
    1.0,
    0.498_575_54,
    0.112_535_61,
    0.014_664_049,
    0.001_132_742_4,
    3.885_494_5e-5,
];

/// erf(x) within 5e-7 of the exact value. No exp, one division: half the instructions of the
/// Abramowitz–Stegun form (whose e^(−x²) alone was a Cody–Waite exp), which made GELU 11 % of a
/// MobileSAM frame.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    // Comparison rather than min so that NaN stays NaN.
    let ax = x.abs();
    let ax = if ax > ERF_CLAMP { ERF_CLAMP } else { ax };
    let t = ax * ax;
    let mut p = ERF_P[5];
    let mut q = ERF_Q[5];
    for k in (0..5).rev() {
        p = p * t + ERF_P[k];
        q = q * t + ERF_Q[k];
    }
    // The fit overshoots 1 by 2e-7 near the clamp; erf never does.
    let y = (ax * p) / q;
    let y = if y > 1.0 { 1.0 } else { y };
    y.copysign(x)
}

/// PyTorch's exact (erf) GELU: x · (1 + erf(x / √2)) / 2.
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::host_test_inputs::erf_f64;

    /// Units in the last place between two finite f32 of the same sign.
    fn ulps(a: f32, b: f32) -> u32 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn exp_is_within_two_ulp_over_the_normal_range() {
        let mut worst = 0;
        // Results from just above the smallest normal number (e^-87) up to near the clamp.
        let mut x = -87.0f32;
        while x < 88.0 {
            let exact = (x as f64).exp() as f32;
            worst = worst.max(ulps(exp(x), exact));
            x += 0.001_37;
        }
        assert!(worst <= 2, "worst error {worst} ulp");
    }

    #[test]
    fn exp_handles_the_edges() {
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert!(exp(f32::NAN).is_nan());
        assert!(exp(1000.0).is_finite() && exp(1000.0) > 1e38);
    }

    #[test]
    fn erf_is_within_its_bound_and_odd() {
        let mut worst = 0f64;
        let mut x = -6.0f32;
        while x < 6.0 {
            let exact = erf_f64(x as f64);
            worst = worst.max((erf(x) as f64 - exact).abs());
            assert_eq!(erf(-x), -erf(x));
            x += 0.000_731;
        }
        assert!(worst < 5e-7, "worst error {worst:e}");
        assert_eq!(erf(f32::INFINITY), 1.0);
        assert!(erf(f32::NAN).is_nan());
    }

    #[test]
    fn gelu_matches_its_definition() {
        let mut x = -8.0f32;
        while x < 8.0 {
            let exact = 0.5 * x as f64 * (1.0 + erf_f64(x as f64 / 2f64.sqrt()));
            assert!(
                (gelu(x) as f64 - exact).abs() <= 1e-6 * (1.0 + exact.abs()),
                "x = {x}"
            );
            x += 0.003_1;
        }
    }
}
