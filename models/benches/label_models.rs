//! Label-model forward passes on the CPU backend (frames/s): Depth-Anything V2 ViT-S at 518×518 and 518×686,
//! MobileSAM's TinyViT at 1024×1024; and — when PyTorch with the reference packages (`depth_anything_v2`,
//! `mobile_sam`) is importable — the reference on the same input in the same invocation, as a ratio.
//!
//! Weights are seeded random values under the official keys (speed does not depend on them).
//!
//!     cargo bench --workspace --bench label_models        (add `-- --frames N`, default 2)

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

mod common;

use std::time::Instant;

use burn::prelude::*;
use deltavla_models::{Checkpoint, DepthAnythingConfig, DepthAnythingV2};
use deltavla_models::{TinyVit, TinyVitConfig};

fn random_checkpoint(keys: Vec<(String, Vec<usize>)>) -> Checkpoint {
    Checkpoint::seeded_random(keys, 0x2545_f491_4f6c_dd1du64)
}

fn main() {
    let frames: usize = std::env::args()
        .skip_while(|a| a != "--frames")
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let device = Device::flex();
    let cfg = DepthAnythingConfig::vits();
    let keys = DepthAnythingV2::expected_keys(&cfg, &device);
    let model = DepthAnythingV2::from_checkpoint(&random_checkpoint(keys), &cfg, &device)
        .expect("random weights fit the config");
    for (h, w) in [(518usize, 518usize), (518, 686)] {
        let x = Tensor::<4>::zeros([1, 3, h, w], &device).add_scalar(0.1);
        let _ = model.forward(x.clone()).into_data(); // warm-up
        let start = Instant::now();
        for _ in 0..frames {
            let _ = model.forward(x.clone()).into_data();
        }
        let ours = frames as f64 / start.elapsed().as_secs_f64();
        let reference = pytorch_reference_fps(
            "from depth_anything_v2.dpt import DepthAnythingV2\n\
             m = DepthAnythingV2(encoder='vits', features=64, out_channels=[48, 96, 192, 384]).eval()",
            h,
            w,
            frames,
        );
        match reference {
            Some(reference) => println!(
                "depth-anything vits {h}x{w}: burn-flex {ours:.3} frames/s, PyTorch reference {reference:.3} frames/s, ratio {:.2}x",
                ours / reference
            ),
            None => println!(
                "depth-anything vits {h}x{w}: burn-flex {ours:.3} frames/s (PyTorch reference not available: skipped)"
            ),
        }
    }

    let cfg = TinyVitConfig::mobile_sam();
    let mut checkpoint = random_checkpoint(TinyVit::expected_keys(&cfg, &device));
    for t in checkpoint
        .tensors
        .iter_mut()
        .filter(|(k, _)| k.ends_with("running_var"))
    {
        // Variances must be positive.
        t.1.values.iter_mut().for_each(|v| *v = 1.0 + v.abs());
    }
    let model = TinyVit::from_checkpoint(&checkpoint, &cfg, &device)
        .expect("random weights fit the config");
    let x = Tensor::<4>::zeros([1, 3, 1024, 1024], &device).add_scalar(0.1);
    let _ = model.forward(x.clone()).into_data();
    let start = Instant::now();
    for _ in 0..frames {
        let _ = model.forward(x.clone()).into_data();
    }
    let ours = frames as f64 / start.elapsed().as_secs_f64();
    let reference = pytorch_reference_fps(
        "from mobile_sam.modeling.tiny_vit_sam import TinyViT\n\
         m = TinyViT(img_size=1024, in_chans=3, num_classes=1000, embed_dims=[64, 128, 160, 320], \
         depths=[2, 2, 6, 2], num_heads=[2, 4, 5, 10], window_sizes=[7, 7, 14, 7], mlp_ratio=4.0, \
         drop_rate=0.0, drop_path_rate=0.0, use_checkpoint=False, mbconv_expand_ratio=4.0, \
         local_conv_size=3, layer_lr_decay=0.8).eval()",
        1024,
        1024,
        frames,
    );
    match reference {
        Some(reference) => println!(
            "mobilesam tinyvit 1024x1024: burn-flex {ours:.3} frames/s, PyTorch reference {reference:.3} frames/s, ratio {:.2}x",
            ours / reference
        ),
        None => println!(
            "mobilesam tinyvit 1024x1024: burn-flex {ours:.3} frames/s (PyTorch reference not available: skipped)"
        ),
    }
}

/// Frames/s of a reference model built by `construct` (which binds `m`) on the same input, single-threaded
/// like the CPU backend, or `None` if it cannot be imported.
fn pytorch_reference_fps(construct: &str, h: usize, w: usize, frames: usize) -> Option<f64> {
    let script = format!(
        "import time, torch\n\
         torch.set_num_threads(1)\n\
         {construct}\n\
         x = torch.full((1, 3, {h}, {w}), 0.1)\n\
         with torch.no_grad():\n\
         \x20   m(x)\n\
         \x20   t = time.perf_counter()\n\
         \x20   for _ in range({frames}): m(x)\n\
         \x20   print({frames} / (time.perf_counter() - t))\n"
    );
    common::python_rate(&script)
}
