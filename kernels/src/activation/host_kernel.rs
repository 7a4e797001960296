//! Softmax over rows and GELU on host slices, for Flex: the vectorisable [`vector_math`] functions in
//! loops compiled for AVX-512, AVX2 and SSE4.1 (chosen at run time) and split across rayon's pool. Every
//! output is one fixed sequence of operations (sums in [`LANES`] partial sums combined in a fixed tree),
//! so the bytes depend neither on the number of threads nor on which instruction set ran.

use multiversion::multiversion;
use rayon::prelude::*;

use super::vector_math;

/// Independent partial sums (and maxima) per row: wide enough for one AVX-512 register.
const LANES: usize = 16;
/// Rows per rayon task (short rows would otherwise be one task each).
const ROW_TASK_ELEMS: usize = 1 << 14;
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
fn softmax_rows_in_task(input: &[f32], output: &mut [f32], row_len: usize) {
    for (row, out) in input
        .chunks_exact(row_len)
        .zip(output.chunks_exact_mut(row_len))
    {
        let split = row_len - row_len % LANES;
        let mut maxima = [f32::NEG_INFINITY; LANES];
        for chunk in row[..split].chunks_exact(LANES) {
            for lane in 0..LANES {
                maxima[lane] = larger(maxima[lane], chunk[lane]);
            }
        }
        let max = row[split..].iter().fold(
            maxima.iter().copied().fold(f32::NEG_INFINITY, larger),
            |m, &x| larger(m, x),
        );

        let mut sums = [0f32; LANES];
        for (o, x) in out[..split]
            .chunks_exact_mut(LANES)
            .zip(row[..split].chunks_exact(LANES))
        {
            for lane in 0..LANES {
                let e = vector_math::exp(x[lane] - max);
                o[lane] = e;
                sums[lane] += e;
            }
        }
        let mut tail = 0f32;
        for (o, &x) in out[split..].iter_mut().zip(&row[split..]) {
            let e = vector_math::exp(x - max);
            *o = e;
            tail += e;
        }
        let inverse = 1.0 / (lane_total(&sums) + tail);
        for o in out.iter_mut() {
            *o *= inverse;
        }
    }
}

/// Softmax of each `row_len`-long row of `input` (row-major), as PyTorch defines it: exp(x − max) / Σ.
pub fn softmax_rows(input: &[f32], row_len: usize) -> Vec<f32> {
    let mut output = vec![0f32; input.len()];
    if row_len == 0 {
        return output;
    }
    let task = (ROW_TASK_ELEMS / row_len).max(1) * row_len;
    output
        .par_chunks_mut(task)
        .zip(input.par_chunks(task))
        .for_each(|(out, rows)| softmax_rows_in_task(rows, out, row_len));
    output
}

#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn gelu_in_task(input: &[f32], output: &mut [f32]) {
    for (o, &x) in output.iter_mut().zip(input) {
        *o = vector_math::gelu(x);
    }
}

/// PyTorch's exact GELU of every element.
pub fn gelu(input: &[f32]) -> Vec<f32> {
    let mut output = vec![0f32; input.len()];
    output
        .par_chunks_mut(ELEMENTWISE_TASK)
        .zip(input.par_chunks(ELEMENTWISE_TASK))
        .for_each(|(out, x)| gelu_in_task(x, out));
    output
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
