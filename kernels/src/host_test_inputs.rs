//! What the host kernels' unit tests share: reproducible inputs and runs in thread pools of chosen sizes.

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
