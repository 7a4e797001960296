//! CPU reference of the masked attention: the textbook two-pass softmax per row in f64, and its exact
//! gradients, computed densely (no tiles, no online softmax) so it shares nothing with the kernels but the
//! definition. The parity tests hold the fused op (on wgpu and on the plain-Burn path) against it and the
//! fixtures.

use super::group_mask::{AttentionShape, Gradients, GroupMask, KERNEL, MAX_DIM};
use crate::error::{KernelError, Result};

/// Softmax attention `softmax(q kᵀ · scale + mask) v` with a group mask.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskedAttention {
    pub mask: GroupMask,
    pub scale: f32,
}

impl MaskedAttention {
    /// The usual scale `1 / sqrt(dim)`.
    pub fn new(mask: GroupMask, dim: usize) -> Self {
        MaskedAttention {
            mask,
            scale: 1.0 / (dim as f32).sqrt(),
        }
    }

    pub(crate) fn check(&self, shape: AttentionShape, tensors: &[&[f32]]) -> Result<()> {
        self.mask.check()?;
        if shape.is_empty() {
            return Err(KernelError::invalid(KERNEL, "empty input"));
        }
        if shape.seq != self.mask.seq() {
            return Err(KernelError::invalid(
                KERNEL,
                format!(
                    "sequence length {} but the mask covers {} tokens",
                    shape.seq,
                    self.mask.seq()
                ),
            ));
        }
        if shape.dim > MAX_DIM {
            return Err(KernelError::invalid(
                KERNEL,
                format!("head dimension {} exceeds {MAX_DIM}", shape.dim),
            ));
        }
        if let Some(t) = tensors.iter().find(|t| t.len() != shape.len()) {
            return Err(KernelError::invalid(
                KERNEL,
                format!(
                    "a tensor has {} values, the shape needs {}",
                    t.len(),
                    shape.len()
                ),
            ));
        }
        Ok(())
    }

    /// Output `[BH, S, D]` and the natural-log log-sum-exp of each row `[BH, S]`.
    pub fn forward(
        &self,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        self.check(shape, &[q, k, v])?;
        Ok(self.forward_reference(shape, q, k, v))
    }

    /// Gradients of `sum(out · dout)` with respect to q, k and v, from the forward pass's out and lse.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        out: &[f32],
        lse: &[f32],
        dout: &[f32],
    ) -> Result<Gradients> {
        self.check(shape, &[q, k, v, out, dout])?;
        if lse.len() != shape.batch_heads * shape.seq {
            return Err(KernelError::invalid(
                KERNEL,
                "lse must have one value per row",
            ));
        }
        Ok(self.backward_reference(shape, q, k, v, lse, dout, out))
    }
}

impl MaskedAttention {
    fn probabilities(
        &self,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        bh: usize,
        i: usize,
    ) -> (Vec<f64>, f64) {
        let (s, d) = (shape.seq, shape.dim);
        let base = bh * s * d;
        let scores: Vec<f64> = (0..s)
            .map(|j| {
                if !self.mask.allows(i, j) {
                    return f64::NEG_INFINITY;
                }
                let dot: f64 = (0..d)
                    .map(|c| f64::from(q[base + i * d + c]) * f64::from(k[base + j * d + c]))
                    .sum();
                dot * f64::from(self.scale)
            })
            .collect();
        let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = scores.iter().map(|&x| (x - max).exp()).sum();
        let lse = max + sum.ln();
        (scores.iter().map(|&x| (x - lse).exp()).collect(), lse)
    }

    fn forward_reference(
        &self,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let (s, d) = (shape.seq, shape.dim);
        let mut out = vec![0f32; shape.len()];
        let mut lse = vec![0f32; shape.batch_heads * s];
        for bh in 0..shape.batch_heads {
            let base = bh * s * d;
            for i in 0..s {
                let (p, row_lse) = self.probabilities(shape, q, k, bh, i);
                lse[bh * s + i] = row_lse as f32;
                for c in 0..d {
                    let value: f64 = (0..s).map(|j| p[j] * f64::from(v[base + j * d + c])).sum();
                    out[base + i * d + c] = value as f32;
                }
            }
        }
        (out, lse)
    }

    /// Exact gradients: dv_j = Σ_i p_ij dout_i, dp_ij = dout_i · v_j, ds_ij = p_ij (dp_ij − Σ_j' p_ij' dp_ij'),
    /// dq_i = scale Σ_j ds_ij k_j, dk_j = scale Σ_i ds_ij q_i. `lse` and `out` are not used: recomputed here.
    #[allow(clippy::too_many_arguments)]
    fn backward_reference(
        &self,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        _lse: &[f32],
        dout: &[f32],
        _out: &[f32],
    ) -> Gradients {
        let (s, d) = (shape.seq, shape.dim);
        let scale = f64::from(self.scale);
        let mut dq = vec![0f64; shape.len()];
        let mut dk = vec![0f64; shape.len()];
        let mut dv = vec![0f64; shape.len()];
        for bh in 0..shape.batch_heads {
            let base = bh * s * d;
            for i in 0..s {
                let (p, _) = self.probabilities(shape, q, k, bh, i);
                let dp: Vec<f64> = (0..s)
                    .map(|j| {
                        (0..d)
                            .map(|c| {
                                f64::from(dout[base + i * d + c]) * f64::from(v[base + j * d + c])
                            })
                            .sum()
                    })
                    .collect();
                let expected: f64 = (0..s).map(|j| p[j] * dp[j]).sum();
                for j in 0..s {
                    if p[j] == 0.0 {
                        continue;
                    }
                    let ds = p[j] * (dp[j] - expected);
                    for c in 0..d {
                        dv[base + j * d + c] += p[j] * f64::from(dout[base + i * d + c]);
                        dq[base + i * d + c] += scale * ds * f64::from(k[base + j * d + c]);
                        dk[base + j * d + c] += scale * ds * f64::from(q[base + i * d + c]);
                    }
                }
            }
        }
        let cast = |x: Vec<f64>| x.into_iter().map(|v| v as f32).collect();
        Gradients {
            dq: cast(dq),
            dk: cast(dk),
            dv: cast(dv),
        }
    }
}
