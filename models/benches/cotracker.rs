//! CoTracker3 offline at the official size on DreamVLA's motion-label workload: a batch of two-frame 224²
//! clips, 784 grid queries at the first frame, through the predictor (384×512, 6 × 6 support grid,
//! 6 iterations). Frames/s (one labelled frame per clip) on Burn's CPU backend, on the wgpu device with
//! `-- --wgpu`, and — when PyTorch and the reference `cotracker` package are importable — the reference
//! on the same input at the same thread count (`-- --threads N`, default 1: rayon's pool on our side,
//! `torch.set_num_threads` on the reference's), as a ratio.
//!
//! Weights are seeded random values under the official keys (speed does not depend on them).
//!
//!     cargo bench --workspace --bench cotracker        (add `-- --clips N`, default 2; `--threads N`; `--wgpu`;
//!                                                      `--reference-glibc-defaults`, see `label_models.rs`)

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

mod common;

use std::time::Instant;

use burn::prelude::*;
use deltavla_models::{Checkpoint, Cotracker3, Cotracker3Config};

const SIDE: usize = 224;
const GRID_STEP: usize = 8;

fn random_checkpoint(keys: Vec<(String, Vec<usize>)>) -> Checkpoint {
    Checkpoint::seeded_random(keys, 0x9e37_79b9_7f4a_7c15u64)
}

/// `clips` two-frame clips of a moving gradient, `[clips, 2, 3, 224, 224]`, values 0..255.
fn video(clips: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(clips * 2 * 3 * SIDE * SIDE);
    for clip in 0..clips {
        for frame in 0..2 {
            for c in 0..3 {
                for y in 0..SIDE {
                    for x in 0..SIDE {
                        let shift = clip * 5 + frame * 3;
                        out.push((((x + shift) * 255 / SIDE + y + c * 40) % 256) as f32);
                    }
                }
            }
        }
    }
    out
}

fn queries(clips: usize) -> Vec<f32> {
    let side = SIDE / GRID_STEP;
    let half = GRID_STEP as f32 / 2.0;
    (0..clips)
        .flat_map(|_| {
            (0..side * side).flat_map(move |i| {
                [
                    0.0,
                    (i % side * GRID_STEP) as f32 + half,
                    (i / side * GRID_STEP) as f32 + half,
                ]
            })
        })
        .collect()
}

fn time_on(device: &Device, clips: usize) -> f64 {
    let cfg = Cotracker3Config::official_offline();
    let keys = Cotracker3::expected_keys(&cfg, device);
    let model = Cotracker3::from_checkpoint(&random_checkpoint(keys), &cfg, device)
        .expect("random weights fit the config");
    let run = || {
        let video = Tensor::<5>::from_data(
            TensorData::new(video(clips), [clips, 2, 3, SIDE, SIDE]),
            device,
        );
        model
            .predict(video, &queries(clips), clips)
            .expect("readback")
    };
    let _ = run(); // warm-up
    let start = Instant::now();
    let _ = run();
    let total = start.elapsed().as_secs_f64();
    // The feature encoder's share: both frames of every clip resized and encoded, nothing else.
    let frames = Tensor::<4>::from_data(
        TensorData::new(video(clips), [clips * 2, 3, SIDE, SIDE]),
        device,
    );
    let resized = model.resize_for_model(frames);
    device.sync().unwrap();
    let start = Instant::now();
    let encoded = model.encode(resized);
    let _ = encoded.features.into_data();
    let encoder = start.elapsed().as_secs_f64();
    println!(
        "  {device:?}: {total:.1} s for {clips} clips, of which the feature encoder {encoder:.1} s ({:.0} %)",
        100.0 * encoder / total
    );
    clips as f64 / total
}

fn main() {
    deltavla_core::host_memory::keep_freed_memory();
    let args: Vec<String> = std::env::args().collect();
    let clips = common::number_after(&args, "--clips", 2);
    let threads = common::number_after(&args, "--threads", 1);
    // Our CPU parallelism (the correlation's host kernel) runs on rayon's pool; PyTorch gets the same count.
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .unwrap();
    let ours = time_on(&Device::flex(), clips);
    println!(
        "cotracker3 offline predictor, {clips} two-frame 224² clips × 784 points, 6 iterations at 384×512, {threads} thread(s):"
    );
    match pytorch_reference_fps(clips, threads, common::reference_glibc_defaults(&args)) {
        Some(reference) => println!(
            "  burn-flex {ours:.4} frames/s, PyTorch reference {reference:.4} frames/s, ratio {:.2}x",
            ours / reference
        ),
        None => println!(
            "  burn-flex {ours:.4} frames/s (PyTorch reference not importable: no ratio)"
        ),
    }
    if args.iter().any(|a| a == "--wgpu") {
        let gpu = time_on(
            &Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
            clips,
        );
        println!(
            "  burn-wgpu {gpu:.4} frames/s, {:.2}x burn-flex (same run)",
            gpu / ours
        );
    }
}

/// Frames/s of the reference predictor on the same workload at `threads` threads, or `None` when torch or the
/// `cotracker` package cannot be imported. The reference predictor takes one clip per call (a batch of two
/// fails in its `coords.view(B * T, N, 2)`), so it runs the clips one after another.
fn pytorch_reference_fps(clips: usize, threads: usize, glibc_defaults: bool) -> Option<f64> {
    let script = format!(
        "import time, torch\n\
         from cotracker.models.core.cotracker.cotracker3_offline import CoTrackerThreeOffline\n\
         from cotracker.predictor import CoTrackerPredictor\n\
         torch.set_num_threads({threads})\n\
         p = CoTrackerPredictor.__new__(CoTrackerPredictor)\n\
         torch.nn.Module.__init__(p)\n\
         p.v2 = False\n\
         p.support_grid_size = 6\n\
         p.model = CoTrackerThreeOffline(stride=4, corr_radius=3, window_len=60).eval()\n\
         p.interp_shape = p.model.model_resolution\n\
         s = {SIDE}; n = s // {GRID_STEP}\n\
         x = torch.arange(s).float()\n\
         video = ((x[None, :] * 255 / s + x[:, None]) % 256).expand(1, 2, 3, s, s).contiguous()\n\
         g = torch.arange(n).float() * {GRID_STEP} + {GRID_STEP} / 2\n\
         q = torch.stack([torch.zeros(n * n), g.repeat(n), g.repeat_interleave(n)], -1)[None]\n\
         with torch.no_grad():\n\
         \x20   p(video, queries=q)\n\
         \x20   t = time.perf_counter()\n\
         \x20   for _ in range({clips}): p(video, queries=q)\n\
         \x20   print({clips} / (time.perf_counter() - t))\n"
    );
    common::python_rate(&script, glibc_defaults)
}
