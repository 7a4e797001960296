//! Fused masked attention (forward + backward) with the PWKE, CV-Atten and all-allowed masks, and VQ nearest
//! code, on the wgpu device; baselines measured in the same run: the all-allowed mask for attention (what a
//! kernel without tile skipping does), the CPU reference for VQ.
//!
//! `cargo bench -p deltavla-kernels --bench attention_vq` (set DELTAVLA_BENCH_LARGE=1 for S = 2048).

use std::time::Instant;

use deltavla_kernels::attention::{AttentionShape, GroupMask, MaskedAttention};
use deltavla_kernels::testing::shared_gpu;
use deltavla_kernels::vq::VqNearest;
use deltavla_kernels::Engine;

fn values(n: usize, salt: usize) -> Vec<f32> {
    (0..n)
        .map(|i| (((i * 2654435761 + salt * 97) % 2000) as f32 / 1000.0) - 1.0)
        .collect()
}

/// Group layouts scaled to `seq` tokens, in the proportions of the fixtures' masks.
fn masks(seq: usize) -> Vec<(&'static str, GroupMask)> {
    let split = |weights: &[usize]| -> Vec<usize> {
        let total: usize = weights.iter().sum();
        let mut sizes: Vec<usize> = weights.iter().map(|w| w * seq / total).collect();
        let assigned: usize = sizes.iter().sum();
        sizes[0] += seq - assigned;
        sizes
    };
    let pwke = vec![true, true, true, true, true, false, true, true, true];
    #[rustfmt::skip]
    let cv: Vec<bool> = [
        [1, 1, 1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0, 0, 0],
        [0, 0, 1, 1, 1, 0, 0, 0], [0, 0, 1, 1, 0, 1, 0, 0], [0, 1, 0, 1, 0, 0, 1, 0], [1, 1, 1, 1, 1, 1, 1, 1],
    ].iter().flatten().map(|&a| a == 1).collect();
    vec![
        (
            "all-allowed",
            GroupMask::from_sizes(&[seq], vec![true]).expect("mask"),
        ),
        (
            "pwke",
            GroupMask::from_sizes(&split(&[29, 23, 25]), pwke).expect("mask"),
        ),
        (
            "cv-atten",
            GroupMask::from_sizes(&split(&[16, 8, 12, 10, 6, 6, 6, 13]), cv).expect("mask"),
        ),
    ]
}

fn main() {
    let gpu = shared_gpu();
    println!("device: {}", gpu.describe());
    let engine = Engine::Wgpu(gpu);
    let mut sizes = vec![256, 1024];
    if std::env::var("DELTAVLA_BENCH_LARGE").is_ok() {
        sizes.push(2048);
    }
    let batch_heads = 4;
    for &seq in &sizes {
        for dim in [64, 128] {
            let shape = AttentionShape {
                batch_heads,
                seq,
                dim,
            };
            let (q, k, v, dout) = (
                values(shape.len(), 1),
                values(shape.len(), 2),
                values(shape.len(), 3),
                values(shape.len(), 4),
            );
            let mut dense_seconds = 0.0;
            for (name, mask) in masks(seq) {
                let skipped = mask.skipped_tile_fraction();
                let attention = MaskedAttention::new(mask, dim);
                let run = || {
                    let (out, lse) = attention
                        .forward(engine, shape, &q, &k, &v)
                        .expect("forward");
                    attention
                        .backward(engine, shape, &q, &k, &v, &out, &lse, &dout)
                        .expect("backward");
                };
                run(); // warm-up: shader compilation
                let start = Instant::now();
                run();
                let seconds = start.elapsed().as_secs_f64();
                if name == "all-allowed" {
                    dense_seconds = seconds;
                }
                let flops = 4.0 * (batch_heads * seq * seq * dim) as f64 * (1.0 - skipped) * 3.5;
                println!(
                    "attention fwd+bwd S={seq:<5} D={dim:<4} {name:<12} skipped tiles {:>5.1}%  {:>8.1} ms  {:>6.2} GFLOP/s  vs all-allowed {:.2}x",
                    100.0 * skipped,
                    seconds * 1e3,
                    flops / seconds / 1e9,
                    dense_seconds / seconds
                );
            }
        }
    }
    for (rows, codes) in [(4096, 8), (4096, 512), (65536, 8), (65536, 512)] {
        let dim = 32;
        let (z, codebook) = (values(rows * dim, 5), values(codes * dim, 6));
        let vq = VqNearest { rows, codes, dim };
        vq.run(engine, &z, &codebook, false).expect("warm-up");
        let start = Instant::now();
        vq.run(engine, &z, &codebook, false).expect("gpu");
        let gpu_seconds = start.elapsed().as_secs_f64();
        let start = Instant::now();
        vq.run(Engine::CpuReference, &z, &codebook, false)
            .expect("cpu");
        let cpu_seconds = start.elapsed().as_secs_f64();
        println!(
            "vq nearest N={rows:<6} K={codes:<4} D={dim}: wgpu {:>8.2} ms, cpu-reference {:>8.2} ms, ratio {:.2}x",
            gpu_seconds * 1e3,
            cpu_seconds * 1e3,
            cpu_seconds / gpu_seconds
        );
    }
}
