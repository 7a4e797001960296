//! OpenVLA forward + backward at a reduced size (every parameter trainable, loss = mean(logits²)), on
//! Burn's CPU backend, against OpenVLA's own PyTorch model class at the same sizes and thread count in the
//! same invocation: tokens per second (batch × multimodal sequence length over the median step) and each
//! process's peak resident memory. Each side runs in its own child process, so the peaks are its own.
//! Also ours with Burn's gradient checkpointing, and LoRA (r = 32, only adapters training) over an f32 and
//! over an f16 base.
//!
//!     PATH=~/ref/openvla-venv/bin:$PATH OPENVLA_REPO=~/ref/openvla \
//!         cargo bench --workspace --bench openvla [-- --steps 3]
//!
//! The reference needs torch, timm 0.9.10 and transformers 4.40.1 (OpenVLA's pins) and a clone of
//! openvla/openvla; without them the bench prints our numbers and "PyTorch reference not available".

use std::process::Command;

use burn::prelude::*;
use burn::tensor::FloatDType;
use deltavla_models::{Checkpoint, LlamaConfig, LoraConfig, OpenVla, OpenVlaConfig, TimmVitConfig};
use deltavla_models::{DINOV2_REG4_ID, SIGLIP_SO400M_ID};

#[allow(dead_code)] // the PyTorch rate helper is for the label-model benches
mod common;

/// The reduced sizes: both ViTs 6 blocks at 224 px (256 patches), a 4-layer 512-wide Llama.
const IMG: usize = 224;
const BATCH: usize = 2;
const TEXT_TOKENS: usize = 24;

fn config() -> OpenVlaConfig {
    let vit = |id: &str, dim: usize| {
        TimmVitConfig::for_timm_id(id, IMG)
            .map(|c| c.with_size(dim, 6, 4))
            .unwrap_or_else(|| unreachable!("OpenVLA's ids are known"))
    };
    OpenVlaConfig {
        featurizer: vit(DINOV2_REG4_ID, 256),
        fused_featurizer: vit(SIGLIP_SO400M_ID, 288),
        llm: LlamaConfig {
            vocab_size: 1024,
            hidden_size: 512,
            intermediate_size: 1376,
            layers: 4,
            heads: 8,
            kv_heads: 8,
            rms_norm_eps: 1e-5,
            rope_theta: 10000.0,
            max_positions: 2048,
        },
    }
}

fn config_json(cfg: &OpenVlaConfig) -> String {
    let vit = |v: &TimmVitConfig| serde_json::json!({"timm_id": v.timm_id, "dim": v.dim, "depth": v.depth, "heads": v.heads});
    serde_json::json!({
        "img": IMG, "batch": BATCH, "text_tokens": TEXT_TOKENS,
        "featurizer": vit(&cfg.featurizer), "fused_featurizer": vit(&cfg.fused_featurizer),
        "llm": {"vocab": cfg.llm.vocab_size, "hidden": cfg.llm.hidden_size,
                "intermediate": cfg.llm.intermediate_size, "layers": cfg.llm.layers, "heads": cfg.llm.heads},
    })
    .to_string()
}

fn peak_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

/// Our side, in this (child) process: prints "<tokens/s> <peak KiB>". With `recompute`, Burn's gradient
/// checkpointing (the trainer's `train.gradient_checkpointing`).
fn ours(steps: usize, recompute: bool, lora: Option<FloatDType>, batch: usize) {
    let cfg = config();
    let device = if recompute {
        Device::flex().autodiff().gradient_checkpointing()
    } else {
        Device::flex().autodiff()
    };
    let keys = OpenVla::expected_keys(&cfg, &Device::flex());
    let weights = Checkpoint::seeded_random(keys, 7);
    let model = match OpenVla::from_store(&weights, &cfg, &device) {
        Ok(model) => model,
        Err(err) => panic!("bench model: {err}"),
    };
    // LoRA: only adapters train, over a base stored as `dtype`.
    let model = match lora {
        Some(dtype) => model
            .attach_lora(&LoraConfig::paper())
            .store_frozen_as(dtype),
        None => model,
    };
    let pixels = Tensor::<4>::random(
        [batch, 6, IMG, IMG],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &device,
    );
    let ids: Vec<Vec<i64>> = (0..batch)
        .map(|b| {
            (0..TEXT_TOKENS)
                .map(|t| {
                    if t == 0 {
                        1
                    } else {
                        (2 + (b * 31 + t * 17) % 1000) as i64
                    }
                })
                .collect()
        })
        .collect();
    let step = || {
        let logits = match model.trace(pixels.clone(), &ids) {
            Ok(trace) => trace.logits,
            Err(err) => panic!("bench inputs: {err}"),
        };
        let seq = logits.dims()[1];
        let grads = logits.powi_scalar(2).mean().backward();
        drop(grads);
        seq
    };
    let seq = step();
    let mut times: Vec<f64> = (0..steps)
        .map(|_| {
            let start = std::time::Instant::now();
            step();
            start.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    println!("{} {}", (batch * seq) as f64 / median, peak_kib());
}

/// Σ over the computed layers of tokens × width: what activation memory per sample scales with (each
/// family keeps its MLP ratio at the reduced sizes, so one constant per element serves all layers).
fn token_widths(
    vit: [(usize, usize, usize); 2],
    lm_layers: usize,
    lm_tokens: usize,
    lm_width: usize,
) -> f64 {
    let vits: usize = vit
        .iter()
        .map(|(blocks, tokens, width)| blocks * tokens * width)
        .sum();
    (vits + lm_layers * lm_tokens * lm_width) as f64
}

/// Activation memory per sample, from the peak at batch 1 and 8 (the slope), for full and LoRA training,
/// with and without gradient checkpointing, extrapolated to openvla-7b by tokens × width over the computed
/// layers.
/// Runs our training child with extra flags: its (tokens/s, peak KiB), or None where it failed.
type RunOurs<'a> = &'a dyn Fn(&[&str]) -> Option<(f64, f64)>;

fn memory_per_sample(run_ours: RunOurs, cfg: &OpenVlaConfig) {
    let patches = cfg.patches();
    let reduced = token_widths(
        [
            (
                cfg.featurizer.feature_block() + 1,
                patches + 5,
                cfg.featurizer.dim,
            ),
            (
                cfg.fused_featurizer.feature_block() + 1,
                patches,
                cfg.fused_featurizer.dim,
            ),
        ],
        cfg.llm.layers,
        patches + TEXT_TOKENS,
        cfg.llm.hidden_size,
    );
    // openvla-7b: DINOv2-L/14 computes 23 of its 24 blocks (261 tokens, width 1024), SigLIP-SO400M 26 of
    // 27 (256 tokens, 1152), Llama-2-7B 32 layers of 4096 over ~290 tokens (256 patches + prompt + actions).
    let full = token_widths([(23, 261, 1024), (26, 256, 1152)], 32, 290, 4096);
    for (label, extra) in [
        ("every parameter trains", &[][..]),
        (
            "every parameter trains, gradient checkpointing",
            &["--recompute"][..],
        ),
        ("LoRA r = 32, f32 base", &["--lora"][..]),
        ("LoRA r = 32, f16 base", &["--lora-f16"][..]),
        (
            "LoRA r = 32, f32 base, gradient checkpointing",
            &["--lora", "--recompute"][..],
        ),
    ] {
        let at = |batch: &str| {
            let mut args = extra.to_vec();
            args.extend(["--batch", batch, "--steps", "2"]);
            run_ours(&args)
        };
        if let (Some(one), Some(eight)) = (at("1"), at("8")) {
            let per_sample = (eight.1 - one.1) * 1024.0 / 7.0;
            let per_element = per_sample / reduced;
            println!(
                "  activations, {label}: {:.1} MiB per sample here ({per_element:.1} bytes per token × width × layer); openvla-7b ≈ {:.2} GB per sample",
                per_sample / (1 << 20) as f64,
                per_element * full / 1e9
            );
        }
    }
}

fn parse(out: &[u8]) -> Option<(f64, f64)> {
    let text = String::from_utf8_lossy(out);
    let mut it = text.split_whitespace();
    Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let steps = common::number_after(&args, "--steps", 3).max(1);
    if args.iter().any(|a| a == "--ours") {
        let lora = if args.iter().any(|a| a == "--lora-f16") {
            Some(FloatDType::F16)
        } else if args.iter().any(|a| a == "--lora") {
            Some(FloatDType::F32)
        } else {
            None
        };
        let batch = common::number_after(&args, "--batch", BATCH).max(1);
        ours(steps, args.iter().any(|a| a == "--recompute"), lora, batch);
        return;
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut thread_counts = vec![1];
    if cores > 1 {
        thread_counts.push(cores);
    }
    let cfg = config();
    let params: usize = OpenVla::expected_keys(&cfg, &Device::flex())
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    println!(
        "openvla reduced: {:.1} M parameters, batch {BATCH}, {} multimodal tokens per sample, forward + backward",
        params as f64 / 1e6,
        cfg.patches() + TEXT_TOKENS
    );
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/benches/python/openvla_reference.py"
    );
    for threads in thread_counts {
        let run_ours = |extra: &[&str]| {
            let exe = std::env::current_exe().unwrap_or_default();
            Command::new(exe)
                .args(["--ours", "--steps", &steps.to_string()])
                .args(extra)
                .env("RAYON_NUM_THREADS", threads.to_string())
                .output()
                .ok()
                .and_then(|o| parse(&o.stdout))
        };
        let ours = run_ours(&[]);
        let recomputed = run_ours(&["--recompute"]);
        let lora32 = run_ours(&["--lora"]);
        let lora16 = run_ours(&["--lora-f16"]);
        let reference = Command::new("python3")
            .arg(script)
            .arg(config_json(&cfg))
            .arg(threads.to_string())
            .arg(steps.to_string())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .and_then(|o| parse(&o.stdout));
        let show =
            |(rate, kib): (f64, f64)| format!("{rate:.1} tokens/s, peak {:.0} MiB", kib / 1024.0);
        match (ours, reference) {
            (Some(a), Some(b)) => println!(
                "  {threads} thread(s): burn-flex {} | pytorch {} | speed {:.2}x, memory {:.2}x",
                show(a),
                show(b),
                a.0 / b.0,
                a.1 / b.1
            ),
            (Some(a), None) => println!(
                "  {threads} thread(s): burn-flex {} | PyTorch reference not available",
                show(a)
            ),
            (None, _) => println!("  {threads} thread(s): our run failed"),
        }
        if let (Some(a), Some(r)) = (ours, recomputed) {
            println!(
                "  {threads} thread(s): burn-flex with gradient checkpointing {} | speed {:.2}x, memory {:.2}x of burn-flex without",
                show(r),
                r.0 / a.0,
                r.1 / a.1
            );
        }
        if threads == 1 {
            memory_per_sample(&run_ours, &cfg);
        }
        if let (Some(a), Some(b)) = (lora32, lora16) {
            println!(
                "  {threads} thread(s): LoRA r = 32 over an f32 base {} | over an f16 base {} | speed {:.2}x, memory {:.2}x",
                show(a),
                show(b),
                b.0 / a.0,
                b.1 / a.1
            );
        }
    }
}
