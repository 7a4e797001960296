//! The dense products on host slices: `gemm` calls on fixed-shape blocks, run in parallel with rayon.

use gemm::{gemm, Parallelism};
use rayon::prelude::*;

/// Rows of a linear layer's input per task. On the 2-core EPYC, 192–512 rows ran at the same speed at 1
/// and 2 threads; 128 lost 10–20 % to per-call packing and 1024 left a core idle on Depth-Anything's
/// 1,370 tokens.
pub const LINEAR_ROW_BLOCK: usize = 256;

/// im2col scratch per convolution task, in floats (1 MiB). Against 256 KiB it halved the time of
/// MobileSAM's 32→64 stride-2 patch embedding (fewer, wider gemm calls) and of SAM's 3×3 neck.
const IM2COL_SCRATCH: usize = 1 << 18;

/// `dst[m×n] = (read_dst ? dst : 0) + lhs[m×k] · rhs[k×n]`, all row-major with the given row strides
/// and unit column strides, on the calling thread.
///
/// # Safety
/// `dst` must be valid for reads and writes of `m` rows of `n` elements `dst_rs` apart, which no other
/// thread touches during the call; `lhs` and `rhs` must be valid for reads of their `m`×`k` and `k`×`n`
/// elements at their row strides.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_rows(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_rs: usize,
    read_dst: bool,
    lhs: *const f32,
    lhs_rs: usize,
    rhs: *const f32,
    rhs_rs: usize,
) {
    // SAFETY: the caller's contract; gemm reads and writes exactly these strided extents.
    unsafe {
        gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            read_dst,
            lhs,
            1,
            lhs_rs as isize,
            rhs,
            1,
            rhs_rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// `x · weight_t + bias` for `x` of `rows` × `inputs` and `weight_t` of `inputs` × `outputs` (row-major),
/// in blocks of [`LINEAR_ROW_BLOCK`] rows.
///
/// # Panics
/// If a slice's length does not match the shape.
pub fn linear(
    x: &[f32],
    rows: usize,
    inputs: usize,
    weight_t: &[f32],
    outputs: usize,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    assert_eq!(x.len(), rows * inputs, "linear: input length");
    assert_eq!(weight_t.len(), inputs * outputs, "linear: weight length");
    if let Some(b) = bias {
        assert_eq!(b.len(), outputs, "linear: bias length");
    }
    let mut out = vec![0f32; rows * outputs];
    if rows == 0 || outputs == 0 {
        return out;
    }
    if inputs == 0 {
        if let Some(b) = bias {
            out.chunks_exact_mut(outputs)
                .for_each(|row| row.copy_from_slice(b));
        }
        return out;
    }
    out.par_chunks_mut(LINEAR_ROW_BLOCK * outputs)
        .zip(x.par_chunks(LINEAR_ROW_BLOCK * inputs))
        .for_each(|(dst, src)| {
            let m = dst.len() / outputs;
            if let Some(b) = bias {
                dst.chunks_exact_mut(outputs)
                    .for_each(|row| row.copy_from_slice(b));
            }
            // SAFETY: `dst` is this task's own m×outputs block, `src` its m×inputs rows, `weight_t`
            // inputs×outputs, all contiguous.
            unsafe {
                gemm_rows(
                    (m, outputs, inputs),
                    dst.as_mut_ptr(),
                    outputs,
                    bias.is_some(),
                    src.as_ptr(),
                    inputs,
                    weight_t.as_ptr(),
                    outputs,
                );
            }
        });
    out
}

/// An ungrouped 2-D convolution's shapes: NCHW input, square kernel, the same stride and zero padding on
/// both axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    pub batch: usize,
    pub inputs: usize,
    pub height: usize,
    pub width: usize,
    pub outputs: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvGeometry {
    pub fn out_height(&self) -> usize {
        (self.height + 2 * self.padding - self.kernel) / self.stride + 1
    }

    pub fn out_width(&self) -> usize {
        (self.width + 2 * self.padding - self.kernel) / self.stride + 1
    }

    /// Rows of the im2col matrix: one per (input channel, kernel row, kernel column).
    fn depth(&self) -> usize {
        self.inputs * self.kernel * self.kernel
    }

    /// A 1×1, stride-1, unpadded convolution reads its input as the im2col matrix itself.
    fn is_pointwise(&self) -> bool {
        self.kernel == 1 && self.stride == 1 && self.padding == 0
    }

    /// Output positions per task: as many as fit the scratch, a multiple of 16, at least 16.
    fn block_positions(&self) -> usize {
        (IM2COL_SCRATCH / self.depth().max(1) / 16 * 16).max(16)
    }
}

/// The output buffer shared by the convolution's tasks, each of which writes only its own columns.
struct SharedOutput(*mut f32);

// SAFETY: the tasks write disjoint (batch, column block) regions of the buffer, which outlives them.
unsafe impl Sync for SharedOutput {}
unsafe impl Send for SharedOutput {}

/// The im2col rows of output positions `p0..p0 + n` of batch item `x` (`[inputs, height, width]`):
/// `cols[r × n + c]` is the input under kernel tap `r` for position `p0 + c`, zero in the padding.
fn im2col_block(x: &[f32], g: &ConvGeometry, p0: usize, n: usize, cols: &mut [f32]) {
    let (k, s, pad) = (g.kernel, g.stride, g.padding);
    let out_w = g.out_width();
    for (r, row) in cols.chunks_exact_mut(n).enumerate() {
        let (ci, ky, kx) = (r / (k * k), r / k % k, r % k);
        let plane = &x[ci * g.height * g.width..(ci + 1) * g.height * g.width];
        // The output columns whose input column `ox·s + kx − pad` lies inside the image.
        let first_ox = pad.saturating_sub(kx).div_ceil(s);
        let end_ox = (g.width + pad).saturating_sub(kx).div_ceil(s).min(out_w);
        let mut c = 0;
        while c < n {
            let (oy, ox0) = ((p0 + c) / out_w, (p0 + c) % out_w);
            let len = (out_w - ox0).min(n - c);
            let segment = &mut row[c..c + len];
            let iy = (oy * s + ky).checked_sub(pad).filter(|&iy| iy < g.height);
            match iy {
                None => segment.fill(0.0),
                Some(iy) => {
                    let line = &plane[iy * g.width..(iy + 1) * g.width];
                    let lo = first_ox.clamp(ox0, ox0 + len);
                    let hi = end_ox.clamp(lo, ox0 + len);
                    segment[..lo - ox0].fill(0.0);
                    segment[hi - ox0..].fill(0.0);
                    let inside = &mut segment[lo - ox0..hi - ox0];
                    if hi == lo {
                        // No input column under this tap in the segment.
                    } else if s == 1 {
                        inside.copy_from_slice(&line[lo + kx - pad..hi + kx - pad]);
                    } else {
                        for (i, v) in inside.iter_mut().enumerate() {
                            *v = line[(lo + i) * s + kx - pad];
                        }
                    }
                }
            }
            c += len;
        }
    }
}

/// The convolution of `x` (`[batch, inputs, height, width]`) with `weight` (`[outputs, inputs, kernel,
/// kernel]`) plus `bias`, as `[batch, outputs, out_height, out_width]`.
///
/// # Panics
/// If a slice's length does not match the geometry, or the kernel is larger than the padded input.
pub fn conv2d(x: &[f32], g: &ConvGeometry, weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    let plane = g.height * g.width;
    assert_eq!(x.len(), g.batch * g.inputs * plane, "conv2d: input length");
    assert_eq!(weight.len(), g.outputs * g.depth(), "conv2d: weight length");
    assert!(
        g.kernel >= 1 && g.stride >= 1 && g.kernel <= g.height.min(g.width) + 2 * g.padding,
        "conv2d: kernel {} stride {} on {}×{} padded by {}",
        g.kernel,
        g.stride,
        g.height,
        g.width,
        g.padding
    );
    if let Some(b) = bias {
        assert_eq!(b.len(), g.outputs, "conv2d: bias length");
    }
    let positions = g.out_height() * g.out_width();
    let mut out = vec![0f32; g.batch * g.outputs * positions];
    if out.is_empty() {
        return out;
    }
    let block = g.block_positions().min(positions);
    let blocks = positions.div_ceil(block);
    let depth = g.depth();
    let shared = SharedOutput(out.as_mut_ptr());
    let shared = &shared;
    (0..g.batch * blocks)
        .into_par_iter()
        .for_each_init(Vec::new, |cols: &mut Vec<f32>, task| {
            let (b, j) = (task / blocks, task % blocks);
            let p0 = j * block;
            let n = block.min(positions - p0);
            let item = &x[b * g.inputs * plane..(b + 1) * g.inputs * plane];
            // SAFETY: rows `b·outputs + co`, columns `p0..p0 + n` belong to this task alone, and lie
            // inside `out`, which outlives the parallel loop.
            let dst = unsafe { shared.0.add(b * g.outputs * positions + p0) };
            if let Some(bias) = bias {
                for (co, &value) in bias.iter().enumerate() {
                    // SAFETY: as above, one row segment of this task's block.
                    unsafe { std::slice::from_raw_parts_mut(dst.add(co * positions), n) }
                        .fill(value);
                }
            }
            if depth == 0 {
                return;
            }
            let (rhs, rhs_rs) = if g.is_pointwise() {
                (item[p0..].as_ptr(), positions)
            } else {
                cols.resize(depth * n, 0.0);
                im2col_block(item, g, p0, n, &mut cols[..depth * n]);
                (cols.as_ptr(), n)
            };
            // SAFETY: `dst` as above (outputs rows of n at stride `positions`); `weight` is
            // outputs×depth; `rhs` is depth rows of n at stride `rhs_rs` inside `item` or `cols`.
            unsafe {
                gemm_rows(
                    (g.outputs, n, depth),
                    dst,
                    positions,
                    bias.is_some(),
                    weight.as_ptr(),
                    depth,
                    rhs,
                    rhs_rs,
                );
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::host_test_inputs::in_pool;

    fn pseudo_random(n: usize, seed: u32) -> Vec<f32> {
        crate::host_test_inputs::pseudo_random(n, seed, -1.0, 1.0)
    }

    /// The convolution in f64 straight from its definition, one output element at a time: each value
    /// and the sum of its terms' magnitudes (which bounds f32 rounding).
    fn conv_reference(
        x: &[f32],
        g: &ConvGeometry,
        w: &[f32],
        bias: Option<&[f32]>,
    ) -> Vec<(f64, f64)> {
        let (oh, ow, k) = (g.out_height(), g.out_width(), g.kernel);
        let mut out = Vec::with_capacity(g.batch * g.outputs * oh * ow);
        for b in 0..g.batch {
            for co in 0..g.outputs {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut sum = bias.map_or(0.0, |b| b[co] as f64);
                        let mut magnitude = sum.abs();
                        for ci in 0..g.inputs {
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
                                    let xi = ((b * g.inputs + ci) * g.height + iy as usize)
                                        * g.width
                                        + ix as usize;
                                    let wi = ((co * g.inputs + ci) * k + ky) * k + kx;
                                    let term = x[xi] as f64 * w[wi] as f64;
                                    sum += term;
                                    magnitude += term.abs();
                                }
                            }
                        }
                        out.push((sum, magnitude));
                    }
                }
            }
        }
        out
    }

    /// Each value within 2⁻²⁰ (about 8 f32 ulps) of its terms' summed magnitude of the f64 value: f32
    /// rounding over a few thousand terms stays far inside it, a wrong tap or a missed term does not.
    fn assert_close(got: &[f32], want: &[(f64, f64)], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        for (i, (&g, &(w, magnitude))) in got.iter().zip(want).enumerate() {
            assert!(
                (g as f64 - w).abs() <= (magnitude + 1e-3) / (1u32 << 20) as f64,
                "{what}[{i}]: {g} vs {w}"
            );
        }
    }

    fn geometries() -> Vec<ConvGeometry> {
        let g = |batch, inputs, height, width, outputs, kernel, stride, padding| ConvGeometry {
            batch,
            inputs,
            height,
            width,
            outputs,
            kernel,
            stride,
            padding,
        };
        vec![
            // Patch-embedding-like: stride 2, padding 1, odd sizes so blocks end mid-row.
            g(2, 3, 37, 29, 8, 3, 2, 1),
            // Enough im2col depth that one task holds fewer positions than a row.
            g(1, 300, 9, 23, 5, 3, 1, 1),
            // Pointwise: the input is the im2col matrix.
            g(2, 7, 11, 13, 6, 1, 1, 0),
            // 1×1 with stride: not pointwise.
            g(1, 4, 10, 9, 3, 1, 2, 0),
            // Patchify (ViT patch embedding): kernel = stride, no padding.
            g(1, 3, 28, 42, 4, 14, 14, 0),
            // Padding wider than the kernel reach.
            g(1, 2, 3, 4, 2, 3, 1, 2),
            // Stride 3, kernel 5, padding 2.
            g(1, 3, 17, 16, 4, 5, 3, 2),
        ]
    }

    #[test]
    fn convolution_matches_its_definition() {
        for (i, g) in geometries().iter().enumerate() {
            let x = pseudo_random(g.batch * g.inputs * g.height * g.width, 1 + i as u32);
            let w = pseudo_random(g.outputs * g.depth(), 100 + i as u32);
            let b = pseudo_random(g.outputs, 200 + i as u32);
            for bias in [None, Some(b.as_slice())] {
                let got = conv2d(&x, g, &w, bias);
                let want = conv_reference(&x, g, &w, bias);
                assert_close(&got, &want, &format!("{g:?} bias {}", bias.is_some()));
            }
        }
    }

    #[test]
    fn linear_matches_its_definition_on_ragged_blocks() {
        for (rows, inputs, outputs) in [(1, 5, 3), (LINEAR_ROW_BLOCK + 7, 33, 17), (600, 64, 1)] {
            let x = pseudo_random(rows * inputs, rows as u32);
            let w = pseudo_random(inputs * outputs, 7 + inputs as u32);
            let b = pseudo_random(outputs, 9);
            for bias in [None, Some(b.as_slice())] {
                let got = linear(&x, rows, inputs, &w, outputs, bias);
                let want: Vec<(f64, f64)> = (0..rows * outputs)
                    .map(|i| {
                        let (r, o) = (i / outputs, i % outputs);
                        let terms = (0..inputs)
                            .map(|c| x[r * inputs + c] as f64 * w[c * outputs + o] as f64);
                        let bias = bias.map_or(0.0, |b| b[o] as f64);
                        let sum = terms.clone().sum::<f64>() + bias;
                        (sum, terms.map(f64::abs).sum::<f64>() + bias.abs())
                    })
                    .collect();
                assert_close(&got, &want, &format!("linear {rows}×{inputs}×{outputs}"));
            }
        }
        // No inputs: the bias alone.
        assert_eq!(
            linear(&[], 2, 0, &[], 2, Some(&[1.5, -2.0])),
            [1.5, -2.0, 1.5, -2.0]
        );
    }

    #[test]
    fn same_bits_at_any_thread_count() {
        let g = ConvGeometry {
            batch: 2,
            inputs: 16,
            height: 45,
            width: 38,
            outputs: 24,
            kernel: 3,
            stride: 1,
            padding: 1,
        };
        let x = pseudo_random(g.batch * g.inputs * g.height * g.width, 3);
        let w = pseudo_random(g.outputs * g.depth(), 4);
        let b = pseudo_random(g.outputs, 5);
        let conv = || conv2d(&x, &g, &w, Some(&b));
        let (rows, inputs, outputs) = (3 * LINEAR_ROW_BLOCK + 11, 96, 80);
        let lx = pseudo_random(rows * inputs, 6);
        let lw = pseudo_random(inputs * outputs, 7);
        let lb = pseudo_random(outputs, 8);
        let lin = || linear(&lx, rows, inputs, &lw, outputs, Some(&lb));
        let (conv1, lin1) = (in_pool(1, conv), in_pool(1, lin));
        for threads in [2, 3] {
            assert_eq!(in_pool(threads, conv), conv1, "conv at {threads} threads");
            assert_eq!(in_pool(threads, lin), lin1, "linear at {threads} threads");
        }
    }
}
