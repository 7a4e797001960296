//! Multi-head self-attention on a fused `[B, N, 3C]` projection, on host slices: one rayon task per
//! (batch item, head, block of queries). Each task multiplies its queries by every key, takes the
//! scaled softmax of those scores in place and multiplies by the values, all three reading q, k and v
//! where the projection wrote them (strided rows of the `qkv` buffer) and writing the task's head
//! columns of the `[B, N, C]` output, so no head is ever split out, transposed or concatenated. The
//! blocks' shapes depend only on the problem, so every output is the same sums at any thread count.

use rayon::prelude::*;

use crate::activation::scaled_softmax_rows_in_place;

/// Queries per task: their scores (`QUERY_BLOCK × N`) stay in cache through the softmax and the second
/// product. The block size that measured fastest for the earlier tensor-level blocked attention
/// (`models::layers::QUERY_BLOCK`, Depth-Anything V2-S at 1 and 2 threads); not re-tuned for this kernel.
pub const QUERY_BLOCK: usize = 128;

/// Where a fused projection keeps each head's q, k and v within a token's `3 · heads · head_dim` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QkvLayout {
    /// timm's and DINOv2's: all heads' q, then all k, then all v.
    PartsThenHeads,
    /// TinyViT's: each head's q, k and v side by side.
    HeadsThenParts,
}

/// The attention's shape: `batch` items of `tokens` tokens, `heads` heads of `head_dim` each.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QkvShape {
    pub batch: usize,
    pub tokens: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub layout: QkvLayout,
}

impl QkvShape {
    fn width(&self) -> usize {
        self.heads * self.head_dim
    }

    /// The offset of `part` (0 q, 1 k, 2 v) of `head` within a token's projection.
    fn offset(&self, part: usize, head: usize) -> usize {
        match self.layout {
            QkvLayout::PartsThenHeads => (part * self.heads + head) * self.head_dim,
            QkvLayout::HeadsThenParts => (head * 3 + part) * self.head_dim,
        }
    }
}

/// The output shared by the tasks, each of which writes only its own (item, query rows, head columns).
struct SharedOutput(*mut f32);

// SAFETY: the tasks write disjoint regions of the buffer, which outlives them.
unsafe impl Sync for SharedOutput {}
unsafe impl Send for SharedOutput {}

/// `dst = lhs · rhs` (`m × k` times `k × n`), every operand with its own row and column strides.
///
/// # Safety
/// Every operand must be valid at its strided extent, and `dst` written by no other thread meanwhile.
#[allow(clippy::too_many_arguments)]
unsafe fn product(
    (m, n, k): (usize, usize, usize),
    dst: (*mut f32, usize),
    lhs: (*const f32, usize, usize),
    rhs: (*const f32, usize, usize),
) {
    // SAFETY: the caller's contract; `read_dst` is false, so `dst` is only written.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.0,
            1,
            dst.1 as isize,
            false,
            lhs.0,
            lhs.2 as isize,
            lhs.1 as isize,
            rhs.0,
            rhs.2 as isize,
            rhs.1 as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `softmax(q kᵀ · scale + bias) v` per head for `qkv` `[batch, tokens, 3 · heads · head_dim]` (in
/// `s.layout`), `bias` `[heads, tokens, tokens]` shared by every item, as `[batch, tokens, heads ·
/// head_dim]`.
///
/// # Panics
/// If `qkv`'s or `bias`'s length does not match the shape.
pub fn qkv_attention(qkv: &[f32], s: &QkvShape, scale: f32, bias: Option<&[f32]>) -> Vec<f32> {
    let (n, c, hd) = (s.tokens, s.width(), s.head_dim);
    assert_eq!(
        qkv.len(),
        s.batch * n * 3 * c,
        "qkv attention: input length"
    );
    if let Some(b) = bias {
        assert_eq!(b.len(), s.heads * n * n, "qkv attention: bias length");
    }
    let len = s.batch * n * c;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    if len == 0 {
        return out;
    }
    let blocks = n.div_ceil(QUERY_BLOCK);
    let shared = SharedOutput(out.as_mut_ptr());
    let shared = &shared;
    (0..s.batch * s.heads * blocks)
        .into_par_iter()
        .for_each_init(Vec::new, |scores: &mut Vec<f32>, task| {
            let (item, head, block) = (
                task / (s.heads * blocks),
                task / blocks % s.heads,
                task % blocks,
            );
            let q0 = block * QUERY_BLOCK;
            let m = QUERY_BLOCK.min(n - q0);
            let rows = &qkv[item * n * 3 * c..(item + 1) * n * 3 * c];
            let (q, k, v) = (
                rows[q0 * 3 * c + s.offset(0, head)..].as_ptr(),
                rows[s.offset(1, head)..].as_ptr(),
                rows[s.offset(2, head)..].as_ptr(),
            );
            scores.resize(m * n, 0.0);
            // SAFETY: q is m rows of hd at stride 3c; kᵀ reads k's n rows of hd (row d of kᵀ is
            // column d of k: stride 1 down, 3c across); `scores` is this task's own m × n.
            unsafe {
                product(
                    (m, n, hd),
                    (scores.as_mut_ptr(), n),
                    (q, 3 * c, 1),
                    (k, 1, 3 * c),
                )
            };
            let bias = bias.map(|b| &b[(head * n + q0) * n..(head * n + q0 + m) * n]);
            scaled_softmax_rows_in_place(scores, n, scale, bias);
            // SAFETY: rows q0..q0 + m, columns head·hd.. of item `item` belong to this task alone and
            // lie inside `out`'s capacity; v is n rows of hd at stride 3c.
            unsafe {
                let dst = shared.0.add((item * n + q0) * c + head * hd);
                product((m, hd, n), (dst, c), (scores.as_ptr(), n, 1), (v, 3 * c, 1));
            }
        });
    // SAFETY: the tasks' (item, query block, head) regions tile the whole output, and each task's
    // product wrote all of its region.
    unsafe { out.set_len(len) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::host_test_inputs::{in_pool, pseudo_random};

    /// The attention in f64 from its definition, one query at a time.
    fn reference(qkv: &[f32], s: &QkvShape, scale: f64, bias: Option<&[f32]>) -> Vec<f64> {
        let (n, c, hd) = (s.tokens, s.width(), s.head_dim);
        let at = |b: usize, t: usize, part: usize, h: usize, d: usize| {
            let within = match s.layout {
                QkvLayout::PartsThenHeads => part * c + h * hd,
                QkvLayout::HeadsThenParts => h * 3 * hd + part * hd,
            };
            qkv[(b * n + t) * 3 * c + within + d] as f64
        };
        let bias_at =
            |h: usize, i: usize, j: usize| bias.map_or(0.0, |v| v[(h * n + i) * n + j] as f64);
        let mut out = vec![0f64; s.batch * n * c];
        for b in 0..s.batch {
            for h in 0..s.heads {
                for i in 0..n {
                    let scores: Vec<f64> = (0..n)
                        .map(|j| {
                            let dot: f64 =
                                (0..hd).map(|d| at(b, i, 0, h, d) * at(b, j, 1, h, d)).sum();
                            dot * scale + bias_at(h, i, j)
                        })
                        .collect();
                    let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = scores.iter().map(|x| (x - max).exp()).collect();
                    let total: f64 = e.iter().sum();
                    for d in 0..hd {
                        out[(b * n + i) * c + h * hd + d] =
                            (0..n).map(|j| e[j] / total * at(b, j, 2, h, d)).sum();
                    }
                }
            }
        }
        out
    }

    #[test]
    fn attention_matches_its_definition_over_ragged_query_blocks() {
        // 2·QUERY_BLOCK + 37 tokens: the last block is short.
        for layout in [QkvLayout::PartsThenHeads, QkvLayout::HeadsThenParts] {
            let s = QkvShape {
                batch: 2,
                tokens: 2 * QUERY_BLOCK + 37,
                heads: 3,
                head_dim: 8,
                layout,
            };
            let qkv = pseudo_random(s.batch * s.tokens * 3 * s.width(), 3, -2.0, 2.0);
            let table = pseudo_random(s.heads * s.tokens * s.tokens, 4, -3.0, 3.0);
            let scale = (s.head_dim as f64).powf(-0.5);
            for bias in [None, Some(table.as_slice())] {
                let got = qkv_attention(&qkv, &s, scale as f32, bias);
                let want = reference(&qkv, &s, scale, bias);
                assert_eq!(got.len(), want.len());
                for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    // Convex combinations of values in [-2, 2]; f32 sums of a few hundred terms.
                    let what = format!("{layout:?} bias {}", bias.is_some());
                    assert!((g as f64 - w).abs() <= 2e-5, "{what} [{i}]: {g} vs {w}");
                }
            }
        }
    }

    #[test]
    fn attention_bytes_do_not_depend_on_the_thread_count() {
        let s = QkvShape {
            batch: 1,
            tokens: 3 * QUERY_BLOCK + 5,
            heads: 2,
            head_dim: 16,
            layout: QkvLayout::HeadsThenParts,
        };
        let qkv = pseudo_random(s.batch * s.tokens * 3 * s.width(), 4, -3.0, 3.0);
        let table = pseudo_random(s.heads * s.tokens * s.tokens, 5, -1.0, 1.0);
        let one = in_pool(1, || qkv_attention(&qkv, &s, 0.25, Some(&table)));
        for threads in [2, 3] {
            let many = in_pool(threads, || qkv_attention(&qkv, &s, 0.25, Some(&table)));
            assert!(one
                .iter()
                .zip(&many)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }
}
