//! Label-model forward passes (frames/s) at the official sizes: Depth-Anything V2 ViT-S at 518×518 and
//! 518×686, MobileSAM's TinyViT and SAM ViT-B at 1024×1024. Each runs on Burn's CPU backend (Flex) at 1
//! thread and at every core (rayon's pool, which Flex's parallel paths use), and on Burn's wgpu backend when
//! the best adapter is a real GPU (or with `--wgpu`: lavapipe too), in batches. When PyTorch and the
//! reference packages (`depth_anything_v2`, `mobile_sam`, `segment_anything`) are importable, the reference
//! runs the same input in the same invocation at the same thread count (on CUDA for the GPU line, when torch
//! sees one), and the ratio is printed (`… ratio N.NNx`; above 1 means we are faster). README, "Benchmarks",
//! says how to set the reference up.
//!
//! Each side's number is its fastest pass: the two sides take turns (`--rounds` rounds of `--frames`
//! passes each, ours then the reference's, after a warm-up pass), so a slow spell of a shared machine
//! hits both, and the fastest pass is the one least disturbed by it. On the 2-core VM the mean of one
//! block of passes moved by up to 30 % between runs.
//!
//! Weights are seeded random values under the official keys (speed does not depend on them).
//!
//!     cargo bench --workspace --bench label_models
//!         [-- --frames N (default 2)] [--rounds R (default 2)] [--only depth|tinyvit|sam-b]
//!         [--gpu-batch N (default 8)] [--wgpu] [--reference-glibc-defaults]
//!
//! Both sides run under the binaries' heap policy (`deltavla_core::host_memory`: freed memory kept for
//! reuse, which speeds PyTorch up as much as us); `--reference-glibc-defaults` runs the reference under
//! glibc's defaults instead, as a plain PyTorch script would.

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

mod common;

use std::time::Instant;

use burn::prelude::*;
use deltavla_kernels::{DeviceOptions, DeviceSelector, GpuDevice};
use deltavla_models::{Checkpoint, DepthAnythingConfig, DepthAnythingV2};
use deltavla_models::{SamVit, SamVitConfig, TinyVit, TinyVitConfig};

fn random_checkpoint(keys: Vec<(String, Vec<usize>)>) -> Checkpoint {
    let mut checkpoint = Checkpoint::seeded_random(keys, 0x2545_f491_4f6c_dd1du64);
    for t in checkpoint
        .tensors
        .iter_mut()
        .filter(|(k, _)| k.ends_with("running_var"))
    {
        // Batch-norm variances must be positive.
        t.1.values.iter_mut().for_each(|v| *v = 1.0 + v.abs());
    }
    checkpoint
}

/// A model under test: its forward pass on a `[B, 3, H, W]` input, read back to the host.
type Forward = Box<dyn Fn(Tensor<4>) -> TensorData>;

/// One benchmarked network at one input size, with the Python that builds the same reference network as `m`.
struct Case {
    name: &'static str,
    key: &'static str,
    height: usize,
    width: usize,
    build: fn(&Device) -> Forward,
    reference: &'static str,
}

fn depth_anything(device: &Device) -> Forward {
    let cfg = DepthAnythingConfig::vits();
    let checkpoint = random_checkpoint(DepthAnythingV2::expected_keys(&cfg, device));
    let model = DepthAnythingV2::from_checkpoint(&checkpoint, &cfg, device).unwrap();
    Box::new(move |x| model.forward(x).into_data())
}

fn tiny_vit(device: &Device) -> Forward {
    let cfg = TinyVitConfig::mobile_sam();
    let checkpoint = random_checkpoint(TinyVit::expected_keys(&cfg, device));
    let model = TinyVit::from_checkpoint(&checkpoint, &cfg, device).unwrap();
    Box::new(move |x| model.forward(x).into_data())
}

fn sam_vit_b(device: &Device) -> Forward {
    let cfg = SamVitConfig::vit_b();
    let checkpoint = random_checkpoint(SamVit::expected_keys(&cfg, device));
    let model = SamVit::from_checkpoint(&checkpoint, &cfg, device).unwrap();
    Box::new(move |x| model.forward(x).into_data())
}

const DEPTH_REFERENCE: &str = "from depth_anything_v2.dpt import DepthAnythingV2\n\
m = DepthAnythingV2(encoder='vits', features=64, out_channels=[48, 96, 192, 384]).eval()";
const TINYVIT_REFERENCE: &str = "from mobile_sam.modeling.tiny_vit_sam import TinyViT\n\
m = TinyViT(img_size=1024, in_chans=3, num_classes=1000, embed_dims=[64, 128, 160, 320], \
depths=[2, 2, 6, 2], num_heads=[2, 4, 5, 10], window_sizes=[7, 7, 14, 7], mlp_ratio=4.0, \
drop_rate=0.0, drop_path_rate=0.0, use_checkpoint=False, mbconv_expand_ratio=4.0, \
local_conv_size=3, layer_lr_decay=0.8).eval()";
const SAM_B_REFERENCE: &str = "from functools import partial\n\
from segment_anything.modeling.image_encoder import ImageEncoderViT\n\
m = ImageEncoderViT(depth=12, embed_dim=768, img_size=1024, mlp_ratio=4, \
norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), num_heads=12, patch_size=16, qkv_bias=True, \
use_rel_pos=True, global_attn_indexes=[2, 5, 8, 11], window_size=14, out_chans=256).eval()";

const CASES: &[Case] = &[
    Case {
        name: "depth-anything vits 518x518",
        key: "depth",
        height: 518,
        width: 518,
        build: depth_anything,
        reference: DEPTH_REFERENCE,
    },
    Case {
        name: "depth-anything vits 518x686",
        key: "depth",
        height: 518,
        width: 686,
        build: depth_anything,
        reference: DEPTH_REFERENCE,
    },
    Case {
        name: "mobilesam tinyvit 1024x1024",
        key: "tinyvit",
        height: 1024,
        width: 1024,
        build: tiny_vit,
        reference: TINYVIT_REFERENCE,
    },
    Case {
        name: "sam vit-b 1024x1024",
        key: "sam-b",
        height: 1024,
        width: 1024,
        build: sam_vit_b,
        reference: SAM_B_REFERENCE,
    },
];

/// Frames/s of the fastest of `passes` passes of `forward` on a `batch`-frame input, after one warm-up
/// pass.
fn frames_per_second(
    forward: &Forward,
    device: &Device,
    case: &Case,
    batch: usize,
    passes: usize,
) -> f64 {
    let x = Tensor::<4>::zeros([batch, 3, case.height, case.width], device).add_scalar(0.1);
    let _ = forward(x.clone());
    let fastest = (0..passes)
        .map(|_| {
            let start = Instant::now();
            let _ = forward(x.clone());
            start.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    batch as f64 / fastest
}

/// The faster of two rates, either possibly absent.
fn faster(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    }
}

fn main() {
    deltavla_core::host_memory::keep_freed_memory();
    let args: Vec<String> = std::env::args().collect();
    let glibc_defaults = common::reference_glibc_defaults(&args);
    let frames = common::number_after(&args, "--frames", 2).max(1);
    let rounds = common::number_after(&args, "--rounds", 2).max(1);
    let gpu_batch = common::number_after(&args, "--gpu-batch", 8).max(1);
    let only = args.iter().skip_while(|a| *a != "--only").nth(1).cloned();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut thread_counts = vec![1];
    if cores > 1 {
        thread_counts.push(cores);
    }
    let gpu = gpu_device(args.iter().any(|a| a == "--wgpu"));
    for case in CASES
        .iter()
        .filter(|c| only.as_deref().is_none_or(|k| k == c.key))
    {
        for &threads in &thread_counts {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            // Built inside the pool: Burn's modules are not `Sync`, so the model stays on this side.
            let (ours, reference) = pool.install(|| {
                let flex = Device::flex();
                let forward = (case.build)(&flex);
                let (mut ours, mut reference) = (0f64, None);
                for _ in 0..rounds {
                    ours = ours.max(frames_per_second(&forward, &flex, case, 1, frames));
                    let theirs = reference_fps(case, 1, frames, threads, false, glibc_defaults);
                    reference = faster(reference, theirs);
                }
                (ours, reference)
            });
            report(
                &format!("{} burn-flex {threads} thread(s)", case.name),
                ours,
                reference,
            );
        }
        if let Some((gpu, device)) = &gpu {
            let forward = (case.build)(device);
            let (mut ours, mut reference) = (0f64, None);
            for _ in 0..rounds {
                ours = ours.max(frames_per_second(&forward, device, case, gpu_batch, frames));
                let theirs = reference_fps(case, gpu_batch, frames, cores, true, glibc_defaults);
                reference = faster(reference, theirs);
            }
            report(
                &format!(
                    "{} burn-wgpu batch {gpu_batch} on {}",
                    case.name, gpu.adapter.name
                ),
                ours,
                reference,
            );
        }
    }
}

fn report(what: &str, ours: f64, reference: Option<f64>) {
    match reference {
        Some(reference) => println!(
            "{what}: {ours:.3} frames/s, PyTorch reference {reference:.3} frames/s, ratio {:.2}x",
            ours / reference
        ),
        None => println!("{what}: {ours:.3} frames/s (PyTorch reference not available: no ratio)"),
    }
}

/// The wgpu adapter to time Burn's wgpu backend on: the best adapter when it is a real GPU, or any adapter
/// (lavapipe included) when `force` is set; `None` otherwise.
fn gpu_device(force: bool) -> Option<(GpuDevice, Device)> {
    let options = DeviceOptions {
        selector: if force {
            DeviceSelector::Auto
        } else {
            DeviceSelector::Gpu
        },
        backends: None,
    };
    let gpu = GpuDevice::open(&options).ok()?;
    let device = gpu.burn_device().ok()?;
    Some((gpu, device))
}

/// Frames/s of the reference network of `case` on the same input (`batch` frames), its fastest of `passes`
/// passes after a warm-up, at `threads` threads — on CUDA when `cuda` is set and torch has it — or `None`
/// if it cannot run.
fn reference_fps(
    case: &Case,
    batch: usize,
    passes: usize,
    threads: usize,
    cuda: bool,
    glibc_defaults: bool,
) -> Option<f64> {
    let (h, w) = (case.height, case.width);
    let script = format!(
        "import time, torch\n\
         torch.set_num_threads({threads})\n\
         {construct}\n\
         dev = 'cuda' if {cuda} and torch.cuda.is_available() else 'cpu'\n\
         if {cuda} and dev == 'cpu': raise SystemExit(1)\n\
         m = m.to(dev)\n\
         x = torch.full(({batch}, 3, {h}, {w}), 0.1, device=dev)\n\
         sync = torch.cuda.synchronize if dev == 'cuda' else (lambda: None)\n\
         with torch.no_grad():\n\
         \x20   m(x); sync()\n\
         \x20   fastest = float('inf')\n\
         \x20   for _ in range({passes}):\n\
         \x20       t = time.perf_counter(); m(x); sync()\n\
         \x20       fastest = min(fastest, time.perf_counter() - t)\n\
         \x20   print({batch} / fastest)\n",
        construct = case.reference,
        cuda = if cuda { "True" } else { "False" },
    );
    common::python_rate(&script, glibc_defaults)
}
