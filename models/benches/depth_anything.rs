//! Depth-Anything V2 ViT-S forward pass on the CPU backend at 518×518 and 518×686 (frames/s), and — when a
//! PyTorch install with the reference `depth_anything_v2` package is importable (`DEPTH_ANYTHING_REPO` on
//! `PYTHONPATH`) — the reference on the same frames in the same invocation, as a ratio.
//!
//! Weights are seeded random values under the official keys (speed does not depend on them).
//!
//!     cargo bench -p deltavla-models --bench depth_anything        (add `-- --frames N`, default 2)

use std::collections::BTreeMap;
use std::process::Command;
use std::time::Instant;

use burn::prelude::*;
use deltavla_models::weights::HostTensor;
use deltavla_models::{Checkpoint, DepthAnythingConfig, DepthAnythingV2};

fn random_checkpoint(cfg: &DepthAnythingConfig, device: &Device) -> Checkpoint {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.1
    };
    let tensors: BTreeMap<String, HostTensor> = DepthAnythingV2::expected_keys(cfg, device)
        .into_iter()
        .map(|(key, shape)| {
            let n = shape.iter().product();
            let values = (0..n).map(|_| next()).collect();
            (key, HostTensor { shape, values })
        })
        .collect();
    Checkpoint {
        path: "random-vits".into(),
        sha256: String::new(),
        tensors,
    }
}

fn main() {
    let frames: usize = std::env::args()
        .skip_while(|a| a != "--frames")
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let device = Device::flex();
    let cfg = DepthAnythingConfig::vits();
    let model = DepthAnythingV2::from_checkpoint(&random_checkpoint(&cfg, &device), &cfg, &device)
        .expect("random weights fit the config");
    for (h, w) in [(518usize, 518usize), (518, 686)] {
        let x = Tensor::<4>::zeros([1, 3, h, w], &device).add_scalar(0.1);
        let _ = model.forward(x.clone()).into_data(); // warm-up
        let start = Instant::now();
        for _ in 0..frames {
            let _ = model.forward(x.clone()).into_data();
        }
        let ours = frames as f64 / start.elapsed().as_secs_f64();
        match pytorch_reference_fps(h, w, frames) {
            Some(reference) => println!(
                "depth-anything vits {h}x{w}: burn-flex {ours:.3} frames/s, PyTorch reference {reference:.3} frames/s, ratio {:.2}x",
                ours / reference
            ),
            None => println!(
                "depth-anything vits {h}x{w}: burn-flex {ours:.3} frames/s (PyTorch reference not available: skipped)"
            ),
        }
    }
}

/// Frames/s of the reference implementation on the same input, or `None` if it cannot be imported.
fn pytorch_reference_fps(h: usize, w: usize, frames: usize) -> Option<f64> {
    let script = format!(
        "import time, torch\n\
         from depth_anything_v2.dpt import DepthAnythingV2\n\
         torch.set_num_threads(1)\n\
         m = DepthAnythingV2(encoder='vits', features=64, out_channels=[48, 96, 192, 384]).eval()\n\
         x = torch.full((1, 3, {h}, {w}), 0.1)\n\
         with torch.no_grad():\n\
         \x20   m(x)\n\
         \x20   t = time.perf_counter()\n\
         \x20   for _ in range({frames}): m(x)\n\
         \x20   print({frames} / (time.perf_counter() - t))\n"
    );
    let output = Command::new("python3").arg("-c").arg(script).output().ok()?;
    if !output.status.success() {
        return None;
    }
    String::from_utf8_lossy(&output.stdout).trim().parse().ok()
}
