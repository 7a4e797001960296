//! Softmax over rows and GELU on host slices, for Flex: the vectorisable [`vector_math`] functions in
//! loops compiled for AVX-512, AVX2 and SSE4.1 (chosen at run time) and split across rayon's pool. Every
//! output is one fixed sequence of operations (sums in [`LANES`] partial sums combined in a fixed tree),
//! so the bytes depend neither on the number of threads nor on which instruction set ran.

use std::mem::MaybeUninit;

use multiversion::multiversion;
use rayon::prelude::*;

use crate::uninit::assume_init;

use super::vector_math;

/// Independent partial sums (and maxima) per row: wide enough for one AVX-512 register.
const LANES: usize = 16;
/// Rows per rayon task (short rows would otherwise be one task each).
const ROW_TASK_ELEMS: usize = 1 << 14;
/// Elements the GELU loops compute side by side: four AVX2 vectors (two AVX-512 ones).
const GELU_GROUP: usize = 32;
/// Elements per rayon task of the elementwise GELU.
const ELEMENTWISE_TASK: usize = 1 << 15;

fn larger(a: f32, b: f32) -> f32 {
    if b > a {
        b
    } else {
        a
    }
}

/// The lanes' fixed-order total.
fn lane_total(lanes: &[f32; LANES]) -> f32 {
    let mut width = LANES;
    let mut level = *lanes;
    while width > 1 {
        width /= 2;
        for i in 0..width {
            level[i] += level[i + width];
        }
    }
    level[0]
}

#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn softmax_rows_in_task(input: &[f32], output: &mut [MaybeUninit<f32>], row_len: usize) {
    for (row, slots) in input
        .chunks_exact(row_len)
        .zip(output.chunks_exact_mut(row_len))
    {
        // The row written once into the output, then exponentiated and normalised in place.
        for (o, &x) in slots.iter_mut().zip(row) {
            o.write(x);
        }
        // SAFETY: the loop above wrote every element of the row.
        normalise_row(unsafe { assume_init(slots) });
    }
}

/// `row ← exp(row − max) / Σ exp(row − max)` in place: the softmax of scores already written.
#[inline(always)]
fn normalise_row(out: &mut [f32]) {
    let split = out.len() - out.len() % LANES;
    let mut maxima = [f32::NEG_INFINITY; LANES];
    for chunk in out[..split].chunks_exact(LANES) {
        for lane in 0..LANES {
            maxima[lane] = larger(maxima[lane], chunk[lane]);
        }
    }
    let max = out[split..].iter().fold(
        maxima.iter().copied().fold(f32::NEG_INFINITY, larger),
        |m, &x| larger(m, x),
    );

    let mut sums = [0f32; LANES];
    for o in out[..split].chunks_exact_mut(LANES) {
        for lane in 0..LANES {
            let e = vector_math::exp(o[lane] - max);
            o[lane] = e;
            sums[lane] += e;
        }
    }
    let mut tail = 0f32;
    for o in out[split..].iter_mut() {
        let e = vector_math::exp(*o - max);
        *o = e;
        tail += e;
    }
    let inverse = 1.0 / (lane_total(&sums) + tail);
    for o in out.iter_mut() {
        *o *= inverse;
    }
}

/// The softmax of each `row_len`-long row of `scores · scale + bias` (`bias` as long as `scores`), in
/// place on the calling thread (the same operations as [`softmax_rows`] after the scale and bias).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn scaled_softmax_rows_in_place(
    scores: &mut [f32],
    row_len: usize,
    scale: f32,
    bias: Option<&[f32]>,
) {
    match bias {
        None => scores.iter_mut().for_each(|v| *v *= scale),
        Some(b) => scores
            .iter_mut()
            .zip(b)
            .for_each(|(v, &b)| *v = *v * scale + b),
    }
    for row in scores.chunks_exact_mut(row_len) {
        normalise_row(row);
    }
}

/// Softmax of each `row_len`-long row of `input` (row-major), as PyTorch defines it: exp(x − max) / Σ.
///
/// # Panics
/// If the input is not a whole number of rows.
pub fn softmax_rows(input: &[f32], row_len: usize) -> Vec<f32> {
    let n = input.len();
    let mut output = Vec::with_capacity(n);
    if row_len == 0 || n == 0 {
        return output;
    }
    assert_eq!(n % row_len, 0, "softmax of {n} values in rows of {row_len}");
    let task = (ROW_TASK_ELEMS / row_len).max(1) * row_len;
    output.spare_capacity_mut()[..n]
        .par_chunks_mut(task)
        .zip(input.par_chunks(task))
        .for_each(|(out, rows)| softmax_rows_in_task(rows, out, row_len));
    // SAFETY: the tasks cover all n slots (every row is whole) and write each.
    unsafe { output.set_len(n) };
    output
}

#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn gelu_in_task(input: &[f32], output: &mut [MaybeUninit<f32>]) {
    // Fixed-size groups the compiler unrolls into independent vectors: one vector at a time left the
    // division's latency exposed.
    let (in_groups, in_tail) = input.as_chunks::<GELU_GROUP>();
    let (out_groups, out_tail) = output.as_chunks_mut::<GELU_GROUP>();
    for (o, x) in out_groups.iter_mut().zip(in_groups) {
        for (o, &x) in o.iter_mut().zip(x) {
            o.write(vector_math::gelu(x));
        }
    }
    for (o, &x) in out_tail.iter_mut().zip(in_tail) {
        o.write(vector_math::gelu(x));
    }
}

/// PyTorch's exact GELU of every element.
pub fn gelu(input: &[f32]) -> Vec<f32> {
    let n = input.len();
    let mut output = Vec::with_capacity(n);
    output.spare_capacity_mut()[..n]
        .par_chunks_mut(ELEMENTWISE_TASK)
        .zip(input.par_chunks(ELEMENTWISE_TASK))
        .for_each(|(out, x)| gelu_in_task(x, out));
    // SAFETY: the chunks cover all n slots and each task writes every slot of its chunk.
    unsafe { output.set_len(n) };
    output
}

/// The exact GELU of every element of `values`, in place on the calling thread (a producer's last step
/// on data still in cache).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn gelu_in_place(values: &mut [f32]) {
    let (groups, tail) = values.as_chunks_mut::<GELU_GROUP>();
    for group in groups {
        for v in group.iter_mut() {
            *v = vector_math::gelu(*v);
        }
    }
    for v in tail.iter_mut() {
        *v = vector_math::gelu(*v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Softmax in f64 straight from its definition.
    fn reference(row: &[f32]) -> Vec<f64> {
        let max = row.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x as f64));
        let e: Vec<f64> = row.iter().map(|&x| (x as f64 - max).exp()).collect();
        let total: f64 = e.iter().sum();
        e.iter().map(|v| v / total).collect()
    }

    fn pseudo_random(n: usize, seed: u32) -> Vec<f32> {
        crate::host_test_inputs::pseudo_random(n, seed, -20.0, 20.0)
    }

    #[test]
    fn softmax_rows_match_the_definition_for_ragged_lengths() {
        for row_len in [1, 3, 16, 17, 100, 1370] {
            let input = pseudo_random(row_len * 5, row_len as u32);
            let out = softmax_rows(&input, row_len);
            for (row, got) in input.chunks(row_len).zip(out.chunks(row_len)) {
                let want = reference(row);
                for (g, w) in got.iter().zip(&want) {
                    assert!((*g as f64 - w).abs() <= 1e-6 * w.max(1e-3), "{g} vs {w}");
                }
            }
        }
    }

    #[test]
    fn softmax_rows_keep_nan_and_mask_negative_infinity() {
        let out = softmax_rows(&[0.0, f32::NEG_INFINITY, 0.0, 1.0, f32::NAN, 2.0], 3);
        assert_eq!(&out[..3], &[0.5, 0.0, 0.5]);
        assert!(out[3..].iter().all(|v| v.is_nan()));
    }

    #[test]
    fn the_bytes_do_not_depend_on_the_thread_count() {
        let input = pseudo_random(1370 * 64 + 7 * 1370, 9);
        let run = |threads: usize| {
            crate::host_test_inputs::in_pool(threads, || (softmax_rows(&input, 1370), gelu(&input)))
        };
        let one = run(1);
        for threads in [2, 3] {
            let many = run(threads);
            assert!(one
                .0
                .iter()
                .zip(&many.0)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
            assert!(one
                .1
                .iter()
                .zip(&many.1)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }
}
