//! The VQ-VAE training pieces around the nearest-code search, on the host in f64 with a fixed summation
//! order (so they are deterministic whatever engine found the codes). Formulas follow the fixture manifest
//! (VQ-VAE losses, straight-through estimator, vector-quantize-pytorch's EMA with Laplace smoothing).

/// `codebook = mean((sg[z] − q)²)`, `commitment = mean((z − sg[q])²)` (equal values, different gradients),
/// `total = codebook + β · commitment`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VqLosses {
    pub codebook: f32,
    pub commitment: f32,
    pub total: f32,
}

pub fn vq_losses(z: &[f32], quantized: &[f32], beta: f32) -> VqLosses {
    let sum: f64 = z
        .iter()
        .zip(quantized)
        .map(|(&a, &b)| (f64::from(a) - f64::from(b)).powi(2))
        .sum();
    let mean = sum / z.len().max(1) as f64;
    VqLosses {
        codebook: mean as f32,
        commitment: mean as f32,
        total: (mean + f64::from(beta) * mean) as f32,
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct VqGradients {
    /// Of the downstream loss through the straight-through estimator `z + sg(q − z)`: exactly `g`.
    pub z_downstream: Vec<f32>,
    /// The straight-through path gives the codebook no gradient.
    pub codebook_downstream: Vec<f32>,
    /// Of downstream + codebook + β · commitment: `g + 2β (z − q) / (N·D)`.
    pub z_total: Vec<f32>,
    /// `Σ_{i: idx_i = k} 2 (e_k − z_i) / (N·D)`.
    pub codebook_total: Vec<f32>,
}

pub fn vq_gradients(
    z: &[f32],
    codebook: &[f32],
    indices: &[u32],
    g: &[f32],
    dim: usize,
    beta: f32,
) -> VqGradients {
    let n_d = z.len() as f64;
    let mut z_total = Vec::with_capacity(z.len());
    let mut codebook_total = vec![0f64; codebook.len()];
    for (i, &k) in indices.iter().enumerate() {
        let k = k as usize;
        for c in 0..dim {
            let (zv, ev) = (f64::from(z[i * dim + c]), f64::from(codebook[k * dim + c]));
            z_total
                .push((f64::from(g[i * dim + c]) + 2.0 * f64::from(beta) * (zv - ev) / n_d) as f32);
            codebook_total[k * dim + c] += 2.0 * (ev - zv) / n_d;
        }
    }
    VqGradients {
        z_downstream: g.to_vec(),
        codebook_downstream: vec![0.0; codebook.len()],
        z_total,
        codebook_total: codebook_total.into_iter().map(|v| v as f32).collect(),
    }
}

/// EMA codebook statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct EmaState {
    /// `[K]`
    pub cluster_size: Vec<f32>,
    /// `[K × D]`
    pub embed_avg: Vec<f32>,
}

/// One EMA step: returns (per-code counts, per-code sums of assigned rows, new codebook) and updates `state`.
pub fn ema_update(
    state: &mut EmaState,
    z: &[f32],
    indices: &[u32],
    dim: usize,
    decay: f32,
    eps: f32,
) -> (Vec<u64>, Vec<f32>, Vec<f32>) {
    let codes = state.cluster_size.len();
    let mut counts = vec![0u64; codes];
    let mut sums = vec![0f64; codes * dim];
    for (i, &k) in indices.iter().enumerate() {
        counts[k as usize] += 1;
        for c in 0..dim {
            sums[k as usize * dim + c] += f64::from(z[i * dim + c]);
        }
    }
    let (decay, eps) = (f64::from(decay), f64::from(eps));
    let cluster: Vec<f64> = state
        .cluster_size
        .iter()
        .zip(&counts)
        .map(|(&cs, &n)| f64::from(cs) + (1.0 - decay) * (n as f64 - f64::from(cs)))
        .collect();
    let average: Vec<f64> = state
        .embed_avg
        .iter()
        .zip(&sums)
        .map(|(&ea, &s)| f64::from(ea) + (1.0 - decay) * (s - f64::from(ea)))
        .collect();
    let total: f64 = cluster.iter().sum();
    let mut codebook = vec![0f32; codes * dim];
    for k in 0..codes {
        // Laplace smoothing keeps unused codes from dividing by zero.
        let smoothed = (cluster[k] + eps) / (total + codes as f64 * eps) * total;
        for c in 0..dim {
            codebook[k * dim + c] = (average[k * dim + c] / smoothed) as f32;
        }
    }
    state.cluster_size = cluster.iter().map(|&v| v as f32).collect();
    state.embed_avg = average.iter().map(|&v| v as f32).collect();
    (
        counts,
        sums.into_iter().map(|v| v as f32).collect(),
        codebook,
    )
}

/// Codebook usage of one batch, for the trainer's logs.
#[derive(Debug, Clone, PartialEq)]
pub struct Usage {
    pub counts: Vec<u64>,
    /// Codes used at least once.
    pub used: usize,
    /// `exp(entropy)` of the assignment distribution: K when uniform, 1 when collapsed.
    pub perplexity: f64,
}

pub fn codebook_usage(indices: &[u32], codes: usize) -> Usage {
    let mut counts = vec![0u64; codes];
    for &k in indices {
        counts[k as usize] += 1;
    }
    let n = indices.len().max(1) as f64;
    let entropy: f64 = counts
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = c as f64 / n;
            -p * p.ln()
        })
        .sum();
    Usage {
        used: counts.iter().filter(|&&c| c > 0).count(),
        counts,
        perplexity: entropy.exp(),
    }
}

/// Replaces codes used fewer than `min_count` times by batch rows, the worst-quantised rows first (largest
/// squared error, then lowest index), so a reset is deterministic. Returns the codes reset.
pub fn reset_dead_codes(
    codebook: &mut [f32],
    counts: &[u64],
    z: &[f32],
    squared_error: &[f32],
    dim: usize,
    min_count: u64,
) -> Vec<usize> {
    let mut candidates: Vec<usize> = (0..squared_error.len()).collect();
    candidates.sort_by(|&a, &b| {
        squared_error[b]
            .total_cmp(&squared_error[a])
            .then(a.cmp(&b))
    });
    let dead: Vec<usize> = (0..counts.len())
        .filter(|&k| counts[k] < min_count)
        .collect();
    for (&k, &row) in dead.iter().zip(&candidates) {
        codebook[k * dim..(k + 1) * dim].copy_from_slice(&z[row * dim..(row + 1) * dim]);
    }
    dead.into_iter().take(candidates.len()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn usage_and_dead_code_reset() {
        let usage = codebook_usage(&[0, 1, 0, 1], 4);
        assert_eq!(usage.used, 2);
        assert!((usage.perplexity - 2.0).abs() < 1e-12);
        let mut codebook = vec![0.0; 8];
        let z = vec![1.0, 1.0, 5.0, 5.0, 2.0, 2.0];
        let reset = reset_dead_codes(&mut codebook, &[3, 0, 0, 1], &z, &[0.1, 9.0, 4.0], 2, 1);
        assert_eq!(reset, vec![1, 2]);
        assert_eq!(&codebook[2..6], &[5.0, 5.0, 2.0, 2.0], "worst rows first");
    }
}
