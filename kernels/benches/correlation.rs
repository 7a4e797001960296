//! CoTracker3's correlation volume: our WGSL kernel vs the plain-Burn formulation (gather the support
//! points, weight the four taps, batched matmul) on the same wgpu device (the GPU where there is one,
//! lavapipe otherwise), and the host kernel vs the plain formulation on Flex (the CPU backend), on rayon's
//! pool (`RAYON_NUM_THREADS`; the plain formulation is single-threaded). The workload is one
//! refinement iteration of DreamVLA's motion labels at CoTracker3's full size: `clips` two-frame clips,
//! 784 queries, 128 channels, radius 3, the four pyramid levels of a 384×512 frame at stride 4.
//!
//! Time is the median of `runs` (after one warm-up). Memory is what the op made the device's pools reserve:
//! pools emptied before, reserved bytes read after the op with its output still held (wgpu only).
//!
//!     cargo bench --workspace --bench correlation      (`DELTAVLA_BENCH_CLIPS=1,4`, `DELTAVLA_BENCH_RUNS=3`)

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::time::Instant;

use burn::backend::DispatchDevice;
use burn::cubecl::MemoryScope;
use burn::tensor::{Device, DeviceKind, Distribution, Tensor};
use deltavla_kernels::correlation::{correlation_volume, correlation_volume_plain};

const POINTS: usize = 784;
const CHANNELS: usize = 128;
const RADIUS: usize = 3;
/// The 384×512 model frame at stride 4, and its three 2 × 2 average-pooled levels.
const LEVELS: [[usize; 2]; 4] = [[96, 128], [48, 64], [24, 32], [12, 16]];

fn list(name: &str, default: &[usize]) -> Vec<usize> {
    std::env::var(name)
        .ok()
        .map(|v| v.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| default.to_vec())
}

/// Bytes the device's pools hold in reserve, after releasing what is unused (None off the cubecl backend).
fn reserved_bytes(device: &Device, release_first: bool) -> Option<u64> {
    match device.clone().inner().as_dispatch() {
        DispatchDevice::Cube(cube) => {
            let client = cube.client();
            if release_first {
                client.memory_cleanup().expect("memory cleanup");
            }
            Some(
                client
                    .memory_report(MemoryScope::Device)
                    .usage()
                    .bytes_reserved,
            )
        }
        _ => None,
    }
}

struct Inputs {
    maps: Vec<Tensor<4>>,
    centres: Vec<Tensor<3>>,
    support: Vec<Tensor<4>>,
}

fn inputs(device: &Device, clips: usize) -> Inputs {
    let frames = clips * 2;
    let uniform = Distribution::Uniform(-1.0, 1.0);
    let mut out = Inputs {
        maps: Vec::new(),
        centres: Vec::new(),
        support: Vec::new(),
    };
    for [h, w] in LEVELS {
        out.maps
            .push(Tensor::random([frames, CHANNELS, h, w], uniform, device));
        let scale = Tensor::<1>::from_floats([w as f32, h as f32], device).reshape([1, 1, 2]);
        out.centres.push(
            Tensor::<3>::random([frames, POINTS, 2], Distribution::Uniform(0.0, 1.0), device)
                * scale,
        );
        let patch = (2 * RADIUS + 1).pow(2);
        out.support.push(Tensor::random(
            [clips, POINTS, CHANNELS, patch],
            uniform,
            device,
        ));
    }
    out
}

type Op = fn(Tensor<4>, Tensor<3>, Tensor<4>, usize) -> deltavla_kernels::Result<Tensor<3>>;

fn all_levels(op: Op, x: &Inputs) -> Vec<Tensor<3>> {
    (0..LEVELS.len())
        .map(|l| {
            op(
                x.maps[l].clone(),
                x.centres[l].clone(),
                x.support[l].clone(),
                RADIUS,
            )
            .unwrap()
        })
        .collect()
}

struct Measured {
    seconds: f64,
    reserved: Option<u64>,
    output: Vec<Tensor<3>>,
}

fn measure(device: &Device, runs: usize, op: Op, x: &Inputs) -> Measured {
    device.sync().unwrap();
    let before = reserved_bytes(device, true);
    let output = all_levels(op, x);
    device.sync().unwrap();
    let reserved = before
        .zip(reserved_bytes(device, false))
        .map(|(b, a)| a.saturating_sub(b));
    let mut times = Vec::new();
    for _ in 0..runs {
        device.sync().unwrap();
        let start = Instant::now();
        drop(all_levels(op, x));
        device.sync().unwrap();
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Measured {
        seconds: times[times.len() / 2],
        reserved,
        output,
    }
}

fn max_difference(a: &[Tensor<3>], b: &[Tensor<3>]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a.clone() - b.clone()).abs().max().into_scalar::<f32>())
        .fold(0.0, f32::max)
}

fn main() {
    let runs = list("DELTAVLA_BENCH_RUNS", &[3])[0].max(1);
    let gpu = Device::wgpu(DeviceKind::DefaultDevice);
    let cpu = Device::flex();
    println!("wgpu device: {gpu:?}");
    println!(
        "\n## correlation volume, one refinement iteration (4 levels), N={POINTS}, C={CHANNELS}, r={RADIUS}, median of {runs}"
    );
    println!("| clips | GMAC | kernel ms (wgpu) | plain Burn ms (wgpu) | speed-up | kernel MiB reserved | plain MiB reserved | max |kernel − plain| | host kernel ms (Flex) | plain Burn ms (Flex) | speed-up |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for clips in list("DELTAVLA_BENCH_CLIPS", &[1, 2]) {
        let on_gpu = inputs(&gpu, clips);
        let kernel = measure(&gpu, runs, correlation_volume, &on_gpu);
        let plain = measure(&gpu, runs, correlation_volume_plain, &on_gpu);
        let difference = max_difference(&kernel.output, &plain.output);
        drop((kernel.output, plain.output));
        let on_cpu = inputs(&cpu, clips);
        let host = measure(&cpu, runs, correlation_volume, &on_cpu);
        let flex = measure(&cpu, runs, correlation_volume_plain, &on_cpu);
        let patch = (2 * RADIUS + 1).pow(2);
        let gmac = (clips * 2 * POINTS * CHANNELS * patch * patch * LEVELS.len()) as f64 / 1e9;
        let mib =
            |b: Option<u64>| b.map_or("n/a".into(), |b| format!("{:.1}", b as f64 / 1048576.0));
        println!(
            "| {clips} | {gmac:.2} | {:.1} | {:.1} | {:.2}× | {} | {} | {difference:.2e} | {:.1} | {:.1} | {:.2}× |",
            kernel.seconds * 1e3,
            plain.seconds * 1e3,
            plain.seconds / kernel.seconds,
            mib(kernel.reserved),
            mib(plain.reserved),
            host.seconds * 1e3,
            flex.seconds * 1e3,
            flex.seconds / host.seconds,
        );
    }
}
