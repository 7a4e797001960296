//! What the host kernels' unit tests share: reproducible inputs, runs in thread pools of chosen sizes, and
//! an f64 erf to check activations against.

/// `n` values uniform in `[lo, hi)` from a fixed linear congruential sequence started at `seed`.
pub(crate) fn pseudo_random(n: usize, seed: u32, lo: f32, hi: f32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32 * (hi - lo) + lo
        })
        .collect()
}

/// `f` run inside a rayon pool of `threads` threads.
pub(crate) fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap_or_else(|e| panic!("a pool of {threads} threads: {e}"))
        .install(f)
}

/// erf in f64 from its Taylor series (|x| < 3) and the asymptotic continued fraction beyond: an
/// independent reference (no shared code or constants with the f32 approximation).
pub(crate) fn erf_f64(x: f64) -> f64 {
    let ax = x.abs();
    let value = if ax < 3.0 {
        let mut term = ax;
        let mut sum = ax;
        let mut n = 0.0;
        while term.abs() > 1e-17 * sum.abs() {
            n += 1.0;
            term *= -ax * ax / n;
            sum += term / (2.0 * n + 1.0);
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc(x) = e^(−x²)/√π · 1/(x + 1/2/(x + 1/(x + 3/2/(x + …)))), 60 terms from the back.
        let mut frac = 0.0;
        for k in (1..60).rev() {
            frac = (k as f64 / 2.0) / (ax + frac);
        }
        1.0 - (-ax * ax).exp() / std::f64::consts::PI.sqrt() / (ax + frac)
    };
    value.copysign(x)
}
