//! The dense products on host slices: `gemm` calls on fixed-shape blocks, run in parallel with rayon.

use std::mem::MaybeUninit;

use gemm::{gemm, Parallelism};
use rayon::prelude::*;

use crate::activation::gelu_in_place;
use crate::uninit::assume_init;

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

/// What a dense product adds and applies element by element: `gelu?(residual + scale · (product +
/// bias))`, in PyTorch's order of operations. The bias is written into the output first and the product
/// accumulated onto it; the scale, residual and GELU run on each block while it is still in cache, so
/// none of them is a pass of its own.
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// One value per output channel.
    pub bias: Option<&'a [f32]>,
    /// One factor per output channel (a ViT's LayerScale).
    pub scale: Option<&'a [f32]>,
    /// A tensor of the output's shape and layout.
    pub residual: Option<&'a [f32]>,
    /// PyTorch's exact GELU last.
    pub gelu: bool,
}

/// Writes `value` into every slot of `out`.
fn fill(out: &mut [MaybeUninit<f32>], value: f32) {
    out.iter_mut().for_each(|o| {
        o.write(value);
    });
}

impl Epilogue<'_> {
    /// The first write of one output row whose elements are the channels: the bias, or zeros.
    fn prefill_row(&self, out: &mut [MaybeUninit<f32>]) {
        match self.bias {
            Some(b) => out.iter_mut().zip(b).for_each(|(o, &b)| {
                o.write(b);
            }),
            None => fill(out, 0.0),
        }
    }

    /// The scale, residual and GELU on one output row whose elements are the channels; `residual` is the
    /// row's own.
    pub(super) fn finish_row(&self, row: &mut [f32], residual: Option<&[f32]>) {
        if let Some(s) = self.scale {
            row.iter_mut().zip(s).for_each(|(v, &s)| *v *= s);
        }
        if let Some(r) = residual {
            row.iter_mut().zip(r).for_each(|(v, &r)| *v += r);
        }
        if self.gelu {
            gelu_in_place(row);
        }
    }

    /// The same on one run of a single channel `channel`.
    pub(super) fn finish_run(&self, run: &mut [f32], channel: usize, residual: Option<&[f32]>) {
        if let Some(s) = self.scale {
            let s = s[channel];
            run.iter_mut().for_each(|v| *v *= s);
        }
        if let Some(r) = residual {
            run.iter_mut().zip(r).for_each(|(v, &r)| *v += r);
        }
        if self.gelu {
            gelu_in_place(run);
        }
    }

    /// Panics unless the per-channel operands have `channels` values and the residual `len`.
    pub(super) fn check_lengths(&self, channels: usize, len: usize, what: &str) {
        for (name, per_channel) in [("bias", self.bias), ("scale", self.scale)] {
            if let Some(v) = per_channel {
                assert_eq!(v.len(), channels, "{what}: {name} length");
            }
        }
        if let Some(r) = self.residual {
            assert_eq!(r.len(), len, "{what}: residual length");
        }
    }

    /// Nothing after the product and bias.
    pub(super) fn is_plain(&self) -> bool {
        self.scale.is_none() && self.residual.is_none() && !self.gelu
    }
}

/// `x · weight_t` with the epilogue, for `x` of `rows` × `inputs` and `weight_t` of `inputs` × `outputs`
/// (row-major), in blocks of [`LINEAR_ROW_BLOCK`] rows. Nothing is zeroed first: each block's first write
/// is its residual and bias.
///
/// # Panics
/// If a slice's length does not match the shape.
pub fn linear(
    x: &[f32],
    rows: usize,
    inputs: usize,
    weight_t: &[f32],
    outputs: usize,
    epilogue: Epilogue<'_>,
) -> Vec<f32> {
    assert_eq!(x.len(), rows * inputs, "linear: input length");
    assert_eq!(weight_t.len(), inputs * outputs, "linear: weight length");
    let len = rows * outputs;
    epilogue.check_lengths(outputs, len, "linear");
    let mut out = Vec::with_capacity(len);
    if len == 0 {
        return out;
    }
    let block = LINEAR_ROW_BLOCK * outputs;
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(block)
        .enumerate()
        .for_each(|(j, slots)| {
            let m = slots.len() / outputs;
            let first = j * LINEAR_ROW_BLOCK;
            slots
                .chunks_exact_mut(outputs)
                .for_each(|row| epilogue.prefill_row(row));
            // SAFETY: every row of the block was just written.
            let dst = unsafe { assume_init(slots) };
            if inputs > 0 {
                let src = &x[first * inputs..(first + m) * inputs];
                // SAFETY: `dst` is this task's own m×outputs block, `src` its m×inputs rows,
                // `weight_t` inputs×outputs, all contiguous.
                unsafe {
                    gemm_rows(
                        (m, outputs, inputs),
                        dst.as_mut_ptr(),
                        outputs,
                        true,
                        src.as_ptr(),
                        inputs,
                        weight_t.as_ptr(),
                        outputs,
                    );
                }
            }
            if !epilogue.is_plain() {
                for (r, row) in dst.chunks_exact_mut(outputs).enumerate() {
                    let at = (first + r) * outputs;
                    let residual = epilogue.residual.map(|res| &res[at..at + outputs]);
                    epilogue.finish_row(row, residual);
                }
            }
        });
    // SAFETY: the blocks cover all `len` slots and each task wrote all of its own.
    unsafe { out.set_len(len) };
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
/// kernel]`) and the epilogue (a residual of the output's shape), as `[batch, outputs, out_height,
/// out_width]`. Nothing is zeroed first: each task's first write is its block's bias.
///
/// # Panics
/// If a slice's length does not match the geometry, or the kernel is larger than the padded input.
pub fn conv2d(x: &[f32], g: &ConvGeometry, weight: &[f32], epilogue: Epilogue<'_>) -> Vec<f32> {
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
    let positions = g.out_height() * g.out_width();
    let len = g.batch * g.outputs * positions;
    epilogue.check_lengths(g.outputs, len, "conv2d");
    let mut out: Vec<f32> = Vec::with_capacity(len);
    if len == 0 {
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
            let base = b * g.outputs * positions + p0;
            // SAFETY: rows `b·outputs + co`, columns `p0..p0 + n` belong to this task alone, and lie
            // inside `out`'s capacity, which outlives the parallel loop.
            let dst = unsafe { shared.0.add(base) };
            for co in 0..g.outputs {
                // SAFETY: one row segment of this task's block, not yet written.
                let slots = unsafe {
                    std::slice::from_raw_parts_mut(
                        dst.add(co * positions).cast::<MaybeUninit<f32>>(),
                        n,
                    )
                };
                let bias = epilogue.bias.map_or(0.0, |b| b[co]);
                fill(slots, bias);
            }
            if depth > 0 {
                let (rhs, rhs_rs) = if g.is_pointwise() {
                    (item[p0..].as_ptr(), positions)
                } else {
                    cols.resize(depth * n, 0.0);
                    im2col_block(item, g, p0, n, &mut cols[..depth * n]);
                    (cols.as_ptr(), n)
                };
                // SAFETY: `dst` as above (outputs rows of n at stride `positions`, all written just
                // now); `weight` is outputs×depth; `rhs` is depth rows of n at stride `rhs_rs` inside
                // `item` or `cols`.
                unsafe {
                    gemm_rows(
                        (g.outputs, n, depth),
                        dst,
                        positions,
                        true,
                        weight.as_ptr(),
                        depth,
                        rhs,
                        rhs_rs,
                    );
                }
            }
            if !epilogue.is_plain() {
                for co in 0..g.outputs {
                    // SAFETY: as above, one row segment of this task's block, written by now.
                    let run = unsafe { std::slice::from_raw_parts_mut(dst.add(co * positions), n) };
                    let at = base + co * positions;
                    epilogue.finish_run(run, co, epilogue.residual.map(|r| &r[at..at + n]));
                }
            }
        });
    // SAFETY: the tasks' (batch item, column block) regions cover every output element, and each task
    // wrote all of its own before the product.
    unsafe { out.set_len(len) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::host_test_inputs::{erf_f64, in_pool};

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

    fn biased(bias: Option<&[f32]>) -> Epilogue<'_> {
        Epilogue {
            bias,
            ..Epilogue::default()
        }
    }

    /// GELU in f64 from its definition.
    fn gelu_f64(x: f64) -> f64 {
        0.5 * x * (1.0 + erf_f64(x / std::f64::consts::SQRT_2))
    }

    /// `gelu(residual + value)` against the f64 value: the pre-activation's rounding bound (as in
    /// [`assert_close`]) times GELU's largest slope (1.13), plus the f32 GELU's own error (1e-6 relative,
    /// as its unit test bounds it).
    fn assert_close_after(got: &[f32], want: &[(f64, f64)], residual: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        for (i, ((&g, &(w, magnitude)), &r)) in got.iter().zip(want).zip(residual).enumerate() {
            let pre = w + r as f64;
            let exact = gelu_f64(pre);
            let bound = 1.13 * (magnitude + r.abs() as f64 + 1e-3) / (1u32 << 20) as f64
                + 1e-6 * (1.0 + exact.abs());
            assert!(
                (g as f64 - exact).abs() <= bound,
                "{what}[{i}]: {g} vs gelu({pre}) = {exact}"
            );
        }
    }

    #[test]
    fn the_epilogue_adds_the_residual_then_applies_the_gelu() {
        for (i, g) in geometries().iter().enumerate() {
            let x = pseudo_random(g.batch * g.inputs * g.height * g.width, 11 + i as u32);
            let w = pseudo_random(g.outputs * g.depth(), 110 + i as u32);
            let b = pseudo_random(g.outputs, 210 + i as u32);
            let len = g.batch * g.outputs * g.out_height() * g.out_width();
            let residual: Vec<f32> = pseudo_random(len, 310 + i as u32)
                .iter()
                .map(|v| 3.0 * v)
                .collect();
            let want = conv_reference(&x, g, &w, Some(&b));
            let after = Epilogue {
                bias: Some(&b),
                scale: None,
                residual: Some(&residual),
                gelu: true,
            };
            assert_close_after(
                &conv2d(&x, g, &w, after),
                &want,
                &residual,
                &format!("{g:?}"),
            );
            // The GELU alone (no residual): a zero residual in the reference.
            let gelu_only = Epilogue {
                residual: None,
                ..after
            };
            let zeros = vec![0f32; len];
            let got = conv2d(&x, g, &w, gelu_only);
            assert_close_after(&got, &want, &zeros, &format!("{g:?} gelu only"));
        }
        let (rows, inputs, outputs) = (LINEAR_ROW_BLOCK + 3, 21, 10);
        let x = pseudo_random(rows * inputs, 41);
        let w = pseudo_random(inputs * outputs, 42);
        let residual = pseudo_random(rows * outputs, 43);
        let want: Vec<(f64, f64)> = (0..rows * outputs)
            .map(|i| {
                let (r, o) = (i / outputs, i % outputs);
                let terms: Vec<f64> = (0..inputs)
                    .map(|c| x[r * inputs + c] as f64 * w[c * outputs + o] as f64)
                    .collect();
                (terms.iter().sum(), terms.iter().map(|t| t.abs()).sum())
            })
            .collect();
        let plus = Epilogue {
            residual: Some(&residual),
            ..Epilogue::default()
        };
        let got = linear(&x, rows, inputs, &w, outputs, plus);
        let pre: Vec<(f64, f64)> = want
            .iter()
            .zip(&residual)
            .map(|(&(v, m), &r)| (v + r as f64, m + r.abs() as f64))
            .collect();
        assert_close(&got, &pre, "linear plus residual");
        let both = Epilogue { gelu: true, ..plus };
        let got = linear(&x, rows, inputs, &w, outputs, both);
        assert_close_after(&got, &want, &residual, "linear plus residual, gelu");
        // LayerScale: the residual plus the scaled product and bias.
        let (b, scale) = (pseudo_random(outputs, 44), pseudo_random(outputs, 45));
        let scaled = Epilogue {
            bias: Some(&b),
            scale: Some(&scale),
            residual: Some(&residual),
            gelu: false,
        };
        let got = linear(&x, rows, inputs, &w, outputs, scaled);
        let pre: Vec<(f64, f64)> = want
            .iter()
            .enumerate()
            .map(|(i, &(v, m))| {
                let (o, r) = (i % outputs, residual[i] as f64);
                let s = scale[o] as f64;
                let biased = v + b[o] as f64;
                (r + s * biased, r.abs() + s.abs() * (m + b[o].abs() as f64))
            })
            .collect();
        assert_close(&got, &pre, "linear, scaled, plus residual");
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
                let got = conv2d(&x, g, &w, biased(bias));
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
                let got = linear(&x, rows, inputs, &w, outputs, biased(bias));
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
            linear(&[], 2, 0, &[], 2, biased(Some(&[1.5, -2.0]))),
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
        let residual = pseudo_random(g.batch * g.outputs * g.height * g.width, 9);
        let scale = pseudo_random(g.outputs, 10);
        let after = Epilogue {
            bias: Some(&b),
            scale: Some(&scale),
            residual: Some(&residual),
            gelu: true,
        };
        let conv = || conv2d(&x, &g, &w, after);
        let (rows, inputs, outputs) = (3 * LINEAR_ROW_BLOCK + 11, 96, 80);
        let lx = pseudo_random(rows * inputs, 6);
        let lw = pseudo_random(inputs * outputs, 7);
        let lb = pseudo_random(outputs, 8);
        let lin = || linear(&lx, rows, inputs, &lw, outputs, biased(Some(&lb)));
        let (conv1, lin1) = (in_pool(1, conv), in_pool(1, lin));
        for threads in [2, 3] {
            assert_eq!(in_pool(threads, conv), conv1, "conv at {threads} threads");
            assert_eq!(in_pool(threads, lin), lin1, "linear at {threads} threads");
        }
    }
}
