//! Frames/s of each preprocessing kernel on the wgpu device against its CPU reference, measured in the same
//! run on the same frames (LIBERO-sized 128×128 inputs, the official model resolutions as outputs).
//!
//! `cargo bench -p deltavla-kernels --bench preprocess` (the device is chosen as in `prep`: $DELTAVLA_DEVICE).
//! Each timing is the median of several repetitions after one warm-up run (which pays shader compilation).
//! GPU timings include upload and read-back: that is what a pipeline stage pays.

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::time::{Duration, Instant};

use deltavla_kernels::preprocess::{
    CotrackerPreprocess, DepthAnythingPreprocess, OpenvlaPreprocess, SamPreprocess,
};
use deltavla_kernels::testing::{shared_gpu, synthetic_frames};
use deltavla_kernels::{Engine, FrameBatch};

const FRAMES: usize = 8;
const REPEATS: usize = 5;

fn median_time(mut run: impl FnMut()) -> Duration {
    run(); // warm-up
    let mut times: Vec<Duration> = (0..REPEATS)
        .map(|_| {
            let start = Instant::now();
            run();
            start.elapsed()
        })
        .collect();
    times.sort();
    times[REPEATS / 2]
}

fn report(name: &str, output: &str, cpu: Duration, gpu: Duration) {
    let fps = |d: Duration| FRAMES as f64 / d.as_secs_f64();
    println!(
        "{name:<26} {output:<14} cpu-reference {:>9.1} frames/s   wgpu {:>9.1} frames/s   wgpu/cpu {:>6.2}x",
        fps(cpu),
        fps(gpu),
        cpu.as_secs_f64() / gpu.as_secs_f64()
    );
}

fn main() {
    let gpu = shared_gpu();
    println!("device: {}", gpu.describe());
    println!("batch: {FRAMES} frames of 128×128 RGB; median of {REPEATS} runs");
    let pixels = synthetic_frames(FRAMES, 128, 128, 1);
    let batch = FrameBatch::new("bench", FRAMES, 128, 128, &pixels).expect("valid batch");

    let depth = DepthAnythingPreprocess::default();
    let cpu = median_time(|| drop(depth.run(Engine::CpuReference, &batch).expect("cpu")));
    let wgpu = median_time(|| drop(depth.run(Engine::Wgpu(gpu), &batch).expect("gpu")));
    report("depth-anything (cubic)", "3×518×518", cpu, wgpu);

    let sam = SamPreprocess::default();
    let cpu = median_time(|| drop(sam.run(Engine::CpuReference, &batch).expect("cpu")));
    let wgpu = median_time(|| drop(sam.run(Engine::Wgpu(gpu), &batch).expect("gpu")));
    report("sam (pil bilinear + pad)", "3×1024×1024", cpu, wgpu);

    let openvla = OpenvlaPreprocess::new(224);
    let cpu = median_time(|| drop(openvla.run(Engine::CpuReference, &batch).expect("cpu")));
    let wgpu = median_time(|| drop(openvla.run(Engine::Wgpu(gpu), &batch).expect("gpu")));
    report("openvla (pil bicubic, 2 norms)", "6×224×224", cpu, wgpu);

    let cotracker = CotrackerPreprocess::default();
    let cpu = median_time(|| drop(cotracker.run(Engine::CpuReference, &batch).expect("cpu")));
    let wgpu = median_time(|| drop(cotracker.run(Engine::Wgpu(gpu), &batch).expect("gpu")));
    report("cotracker (bilinear)", "3×384×512", cpu, wgpu);
}
