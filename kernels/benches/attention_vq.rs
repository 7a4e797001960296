//! The fused ops against Burn's own, same process, same device (Burn's wgpu backend: the GPU where there is
//! one, lavapipe otherwise):
//! - attention fwd+bwd under Autodiff: the fused op vs Burn's `attention` with the same mask as a dense
//!   boolean tensor, for the PWKE, CV-Atten and all-allowed masks; time, and device memory held by the
//!   autodiff graph after the forward (what the backward has to keep: our q, k, v, out, lse vs Burn's
//!   S × S scores). Achieved GFLOP/s counts only allowed score pairs (4·B·H·S²·D forward, 2.5× backward).
//!   The fused pass, the fused forward alone and Burn's pass are timed in turn, round after round, and the
//!   speed-up is the median of the rounds' ratios, so the drift of a shared machine's speed falls on both.
//!   One extra pass of each, outside the timings, compares their outputs and q's gradients: where they
//!   differ, or Burn's pass failed (at S = 4096, H = 4 its 256 MiB S × S buffers exceed what lavapipe
//!   allocates, which surfaces only at that read), no speed-up is given.
//! - VQ nearest code: the fused op vs the same computation in plain Burn ops (distance matrix, argmin,
//!   gather); and three groups (LWVQ's modalities) in one dispatch vs three calls.
//!
//! `cargo bench --workspace --bench attention_vq` (sizes: `DELTAVLA_BENCH_SEQ=256,1024,2048`,
//! `DELTAVLA_BENCH_DIM=64,128`, `DELTAVLA_BENCH_HEADS=4`, `DELTAVLA_BENCH_ROWS=4096,65536`, `DELTAVLA_BENCH_GROUP_ROWS=256,4096`, input
//! types `DELTAVLA_BENCH_DTYPE=f32,f16`, a workgroup-memory cap `DELTAVLA_BENCH_WORKGROUP_BYTES=32768`, the attention's blocking
//! `DELTAVLA_BENCH_BLOCKING=auto|many-rows|whole-rows|split-heads|split-heads-shared`; `DELTAVLA_BENCH_ONLY=vq` skips the attention and `=attention` the VQ; the defaults fit a
//! 2-core CI machine).

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::time::Instant;

use burn::backend::DispatchDevice;
use burn::cubecl::MemoryScope;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Device, DeviceKind, Distribution, FloatDType, Int, Tensor, TensorData};
use deltavla_kernels::attention::{
    fused_masked_attention, AttentionLayout, GroupMask, TileBlocking,
};
use deltavla_kernels::vq::{nearest_codes, nearest_codes_grouped};

fn list(name: &str, default: &[usize]) -> Vec<usize> {
    std::env::var(name)
        .ok()
        .map(|v| v.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| default.to_vec())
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

/// Bytes the device's memory pools hold right now (None off the cubecl backend).
fn device_bytes_in_use(device: &Device) -> Option<u64> {
    match device.clone().inner().as_dispatch() {
        DispatchDevice::Cube(cube) => Some(
            cube.client()
                .memory_report(MemoryScope::Device)
                .usage()
                .bytes_in_use,
        ),
        _ => None,
    }
}

fn sync(device: &Device) {
    device.sync().expect("device sync");
}

struct Measured {
    seconds: f64,
    /// The warm-up pass: with the first mask of a shape it includes compiling the kernels.
    first_seconds: f64,
    graph_bytes: Option<u64>,
}

/// A timed pass: the forward's output, and what finishes the pass with it (the backward, or nothing).
type Pass<'a> = Box<dyn FnMut() -> (Tensor<4>, Box<dyn FnOnce(Tensor<4>)>) + 'a>;

/// One pass, synced before and after: its seconds.
fn timed(device: &Device, pass: &mut Pass) -> f64 {
    sync(device);
    let start = Instant::now();
    let (out, finish) = pass();
    finish(out);
    sync(device);
    start.elapsed().as_secs_f64()
}

/// The bench's backward: of the loss `sum(out ∘ g)`.
fn backward_with(g: Tensor<4>) -> Box<dyn FnOnce(Tensor<4>)> {
    Box::new(move |out: Tensor<4>| drop((out * g).sum().backward()))
}

fn median(mut times: Vec<f64>) -> f64 {
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Each pass's warm-up, which also reads the graph's device memory (bytes in use after the forward minus
/// before it: what the autodiff graph holds for the backward, inputs excluded), then `runs` rounds of one
/// timed pass each, in turn (no memory reads inside them: a read syncs the device). Interleaved, so a
/// change in the machine's load falls on every pass alike: this 2-core VM's speed drifts by tens of percent
/// within a minute. Each pass's median time, and the times of every round (`rounds[round][pass]`).
fn measure_interleaved(
    device: &Device,
    runs: usize,
    passes: &mut [Pass],
) -> (Vec<Measured>, Vec<Vec<f64>>) {
    // (first pass seconds, graph bytes) of each pass's warm-up.
    let warm_ups: Vec<(f64, Option<u64>)> = passes
        .iter_mut()
        .map(|pass| {
            sync(device);
            let first = Instant::now();
            let before = device_bytes_in_use(device);
            let (out, finish) = pass();
            sync(device);
            let after = device_bytes_in_use(device);
            finish(out);
            sync(device);
            let graph_bytes = before.zip(after).map(|(b, a)| a.saturating_sub(b));
            (first.elapsed().as_secs_f64(), graph_bytes)
        })
        .collect();
    let rounds: Vec<Vec<f64>> = (0..runs)
        .map(|_| passes.iter_mut().map(|pass| timed(device, pass)).collect())
        .collect();
    let measured = warm_ups
        .into_iter()
        .enumerate()
        .map(|(i, (first_seconds, graph_bytes))| Measured {
            seconds: median(rounds.iter().map(|round| round[i]).collect()),
            first_seconds,
            graph_bytes,
        })
        .collect();
    (measured, rounds)
}

/// The forward's output and q's gradient under the bench's loss `sum(out ∘ g)`, read back as f32.
/// An error is the pass's own (a buffer the device would not allocate surfaces here, at the first read).
fn out_and_dq(
    out: Tensor<4>,
    q: &Tensor<4>,
    g: &Tensor<4>,
) -> Result<(Vec<f32>, Vec<f32>), String> {
    let grads = (out.clone() * g.clone()).sum().backward();
    let dq = q.grad(&grads).ok_or("no gradient for q")?;
    let host = |t: Tensor<4>| t.try_into_vec_as::<f32>().map_err(|e| format!("{e:?}"));
    Ok((host(out)?, host(dq)?))
}

/// The largest absolute difference, relative to the largest magnitude in `reference` (NaN-safe: a NaN
/// anywhere makes it infinite).
fn relative_difference(reference: &[f32], other: &[f32]) -> f64 {
    let scale = reference
        .iter()
        .fold(0f64, |m, &x| m.max(f64::from(x).abs()));
    let worst = reference.iter().zip(other).fold(0f64, |m, (&a, &b)| {
        let d = (f64::from(a) - f64::from(b)).abs();
        if d.is_nan() {
            f64::INFINITY
        } else {
            m.max(d)
        }
    });
    if scale > 0.0 {
        worst / scale
    } else {
        worst
    }
}

fn attention_bench(device: &Device, batch: usize, heads: usize, runs: usize) {
    println!(
        "\n## attention fwd+bwd under Autodiff, B={batch} H={heads}, median of {runs} interleaved rounds (speed-up: of the rounds' ratios), blocking {}",
        std::env::var("DELTAVLA_BENCH_BLOCKING").unwrap_or_else(|_| "auto".into())
    );
    println!("| S | D | dtype | mask | skipped tiles | fused ms (fwd alone) | Burn ms | speed-up | max \\|Δ\\| out / dq | fused graph MiB | Burn graph MiB | memory ratio | fused GFLOP/s | first pass s fused / Burn |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let ad = device.clone().autodiff();
    for seq in list("DELTAVLA_BENCH_SEQ", &[256, 1024]) {
        for dim in list("DELTAVLA_BENCH_DIM", &[64]) {
            for dtype in dtypes() {
                let shape = [batch, heads, seq, dim];
                // Both sides get the same inputs in `dtype` (Burn's attention computes in it; ours stores it
                // and computes in f32).
                let input = || {
                    Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &ad)
                        .cast(dtype)
                        .require_grad()
                };
                let (q, k, v, g) = (input(), input(), input(), input().detach());
                for (name, mask) in masks(seq) {
                    let layout = with_workgroup_cap(
                        AttentionLayout::new(mask.clone(), dim).expect("layout"),
                    );
                    let fused_forward = || {
                        fused_masked_attention(q.clone(), k.clone(), v.clone(), &layout)
                            .expect("fused attention")
                    };
                    // Burn's mask: true = masked out, dense [B, H, S, S].
                    let forbidden: Vec<bool> = (0..seq * seq)
                        .map(|p| !mask.allows(p / seq, p % seq))
                        .collect();
                    let dense =
                        Tensor::<2, Bool>::from_data(TensorData::new(forbidden, [seq, seq]), &ad)
                            .unsqueeze::<4>()
                            .expand([batch, heads, seq, seq]);
                    let burn_forward = || {
                        attention(
                            q.clone(),
                            k.clone(),
                            v.clone(),
                            Some(dense.clone()),
                            None,
                            AttentionModuleOptions::default(),
                        )
                    };
                    let (measured, rounds) = measure_interleaved(
                        &ad,
                        runs,
                        &mut [
                            Box::new(|| (fused_forward(), backward_with(g.clone()))),
                            // The forward alone (no backward): where the fused pass's time goes.
                            Box::new(|| (fused_forward(), Box::new(drop))),
                            Box::new(|| (burn_forward(), backward_with(g.clone()))),
                        ],
                    );
                    let [fused, fused_alone, burn] = <[Measured; 3]>::try_from(measured)
                        .unwrap_or_else(|_| unreachable!("three passes"));
                    // The speed-up is the median of each round's ratio (both sides timed back to back).
                    let round_speed_up = median(rounds.iter().map(|r| r[2] / r[0]).collect());
                    // One checked pass outside the timings: a baseline that computed something else (or
                    // nothing: a dispatch the device refused leaves its buffers as they were) must not be
                    // reported as a speed-up.
                    let fused_check = out_and_dq(fused_forward(), &q, &g).expect("the fused pass");
                    let burn_check = out_and_dq(burn_forward(), &q, &g);
                    // f32 on both sides agrees to about 1e-6 of the largest value; Burn's f16 arithmetic
                    // to about 1e-3.
                    let burn_ran = burn_check.is_ok();
                    let (speed_up, difference) = match burn_check {
                        Ok((out, dq)) => {
                            let difference = [
                                relative_difference(&fused_check.0, &out),
                                relative_difference(&fused_check.1, &dq),
                            ];
                            let speed_up = if difference.iter().all(|&d| d <= 2e-2) {
                                format!("{round_speed_up:.2}×")
                            } else {
                                "none: results differ".into()
                            };
                            (
                                speed_up,
                                format!("{:.1e} / {:.1e}", difference[0], difference[1]),
                            )
                        }
                        Err(e) => {
                            eprintln!("Burn's attention at S={seq} D={dim} {dtype:?} {name}: {e}");
                            ("none: Burn's pass failed (stderr)".into(), "n/a".into())
                        }
                    };
                    let flops = 4.0
                        * (batch * heads * seq * seq * dim) as f64
                        * layout.allowed_fraction()
                        * 3.5;
                    let mib = |b: Option<u64>| {
                        b.map_or("n/a".into(), |b| format!("{:.1}", b as f64 / 1048576.0))
                    };
                    // A failed pass's time and memory measure nothing.
                    let burn_bytes = burn.graph_bytes.filter(|_| burn_ran);
                    let burn_ms = if burn_ran {
                        format!("{:.2}", burn.seconds * 1e3)
                    } else {
                        "n/a".into()
                    };
                    let burn_first = if burn_ran {
                        format!("{:.1}", burn.first_seconds)
                    } else {
                        "n/a".into()
                    };
                    let ratio = match (fused.graph_bytes, burn_bytes) {
                        (Some(f), Some(b)) if b > 0 => format!("{:.3}", f as f64 / b as f64),
                        _ => "n/a".into(),
                    };
                    println!(
                    "| {seq} | {dim} | {dtype:?} | {name} | {:.0} % | {:.2} ({:.2}) | {burn_ms} | {speed_up} | {difference} | {} | {} | {ratio} | {:.2} | {:.1} / {burn_first} |",
                    100.0 * mask.skipped_tile_fraction(),
                    fused.seconds * 1e3,
                    fused_alone.seconds * 1e3,
                    mib(fused.graph_bytes),
                    mib(burn_bytes),
                    flops / fused.seconds / 1e9,
                    fused.first_seconds,
                );
                }
            }
        }
    }
}

/// `DELTAVLA_BENCH_WORKGROUP_BYTES=N` holds the fused attention's kernels to N bytes of workgroup memory (to
/// measure the blockings a smaller device gets); the device's own limit by default.
fn with_workgroup_cap(layout: AttentionLayout) -> AttentionLayout {
    let layout = with_blocking(layout);
    match std::env::var("DELTAVLA_BENCH_WORKGROUP_BYTES") {
        Ok(bytes) => layout.with_workgroup_memory(
            bytes
                .parse()
                .expect("DELTAVLA_BENCH_WORKGROUP_BYTES: a byte count"),
        ),
        Err(_) => layout,
    }
}

/// `DELTAVLA_BENCH_BLOCKING=many-rows|whole-rows|split-heads|split-heads-shared` picks the fused attention's
/// blocking family (`TileBlocking`: lavapipe's, with subgroups or without; the GPUs', with subgroup
/// shuffles or with its partials added through workgroup memory); the device's own choice (`auto`) by default.
fn with_blocking(layout: AttentionLayout) -> AttentionLayout {
    let blocking = match std::env::var("DELTAVLA_BENCH_BLOCKING").as_deref() {
        Err(_) | Ok("auto") => TileBlocking::Auto,
        Ok("many-rows") => TileBlocking::ManyRows { subgroups: true },
        Ok("whole-rows") => TileBlocking::ManyRows { subgroups: false },
        Ok("split-heads") => TileBlocking::SplitHeads { subgroups: true },
        Ok("split-heads-shared") => TileBlocking::SplitHeads { subgroups: false },
        Ok(other) => panic!(
            "DELTAVLA_BENCH_BLOCKING: unknown blocking {other:?} (auto, many-rows, whole-rows, split-heads, split-heads-shared)"
        ),
    };
    layout.with_blocking(blocking)
}

/// The input element types to measure: `DELTAVLA_BENCH_DTYPE=f32,f16` (both by default).
fn dtypes() -> Vec<FloatDType> {
    let names = std::env::var("DELTAVLA_BENCH_DTYPE").unwrap_or_else(|_| "f32,f16".into());
    names
        .split(',')
        .map(|name| match name.trim() {
            "f32" => FloatDType::F32,
            "f16" => FloatDType::F16,
            other => panic!("DELTAVLA_BENCH_DTYPE: unknown type {other:?} (f32 or f16)"),
        })
        .collect()
}

fn vq_bench(device: &Device, runs: usize) {
    println!("\n## VQ nearest code, D=32, median of {runs}");
    println!("| N | K | fused ms | plain Burn ms | speed-up | indices equal |");
    println!("|---|---|---|---|---|---|");
    let dim = 32;
    for rows in list("DELTAVLA_BENCH_ROWS", &[4096, 65536]) {
        for codes in [8, 512] {
            let z = Tensor::<2>::random([rows, dim], Distribution::Normal(0.0, 1.0), device);
            let codebook =
                Tensor::<2>::random([codes, dim], Distribution::Normal(0.0, 1.0), device);
            let plain = || -> (Tensor<1, Int>, Tensor<2>) {
                let distances = z.clone().powi_scalar(2).sum_dim(1)
                    - z.clone()
                        .matmul(codebook.clone().transpose())
                        .mul_scalar(2.0)
                    + codebook.clone().powi_scalar(2).sum_dim(1).transpose();
                let indices = distances.argmin(1).reshape([rows]);
                let quantized = codebook.clone().select(0, indices.clone());
                (indices, quantized)
            };
            let fused = || {
                let n = nearest_codes(z.clone(), codebook.clone(), false).expect("vq");
                (n.indices, n.quantized)
            };
            let (t_fused, t_plain) = (
                median_seconds(device, runs, fused),
                median_seconds(device, runs, plain),
            );
            let same = agreement(&z, &codebook, fused().0, plain().0);
            println!(
                "| {rows} | {codes} | {:.2} | {:.2} | {:.2}× | {same} |",
                t_fused * 1e3,
                t_plain * 1e3,
                t_plain / t_fused
            );
        }
    }
}

/// The median of `runs` timed calls of `f` after one untimed warm-up call, the device synced around each.
fn median_seconds<T>(device: &Device, runs: usize, f: impl Fn() -> T) -> f64 {
    let mut times = Vec::new();
    for run in 0..=runs {
        sync(device);
        let start = Instant::now();
        let out = f();
        sync(device);
        if run > 0 {
            times.push(start.elapsed().as_secs_f64());
        }
        drop(out);
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Whether two index sets agree; where they do not, which is nearer in f64 on each differing row (both are
/// f32 computations in another order, so a near-tie can go either way).
fn agreement(z: &Tensor<2>, codebook: &Tensor<2>, a: Tensor<1, Int>, b: Tensor<1, Int>) -> String {
    let (a, b) = (
        a.try_into_vec_as::<i64>().unwrap(),
        b.try_into_vec_as::<i64>().unwrap(),
    );
    if a == b {
        return "true".into();
    }
    let dim = z.dims()[1];
    let z: Vec<f32> = z.clone().into_data().try_to_vec().unwrap();
    let codes: Vec<f32> = codebook.clone().into_data().try_to_vec().unwrap();
    let distance = |row: usize, code: usize| -> f64 {
        (0..dim)
            .map(|c| f64::from(z[row * dim + c]) - f64::from(codes[code * dim + c]))
            .map(|d| d * d)
            .sum()
    };
    let (mut fused_nearer, mut plain_nearer, mut ties) = (0, 0, 0);
    for (row, (&x, &y)) in a.iter().zip(&b).enumerate().filter(|(_, (x, y))| x != y) {
        let (dx, dy) = (distance(row, x as usize), distance(row, y as usize));
        match dx.total_cmp(&dy) {
            std::cmp::Ordering::Less => fused_nearer += 1,
            std::cmp::Ordering::Greater => plain_nearer += 1,
            std::cmp::Ordering::Equal => ties += 1,
        }
    }
    format!(
        "false: {} rows differ (nearer in f64: fused {fused_nearer}, plain {plain_nearer}; equal {ties})",
        fused_nearer + plain_nearer + ties
    )
}

/// LWVQ's three modalities: one grouped dispatch against three separate calls, same inputs.
fn vq_grouped_bench(device: &Device, runs: usize) {
    println!(
        "\n## VQ, 3 groups (LWVQ's modalities) in one dispatch vs 3 calls, D=32, median of {runs}"
    );
    println!("| N per group | K | grouped ms | 3 calls ms | speed-up | same bits |");
    println!("|---|---|---|---|---|---|");
    let (groups, dim) = (3, 32);
    for rows in list("DELTAVLA_BENCH_GROUP_ROWS", &[256, 4096]) {
        for codes in [8, 512] {
            let z =
                Tensor::<3>::random([groups, rows, dim], Distribution::Normal(0.0, 1.0), device);
            let books =
                Tensor::<3>::random([groups, codes, dim], Distribution::Normal(0.0, 1.0), device);
            let grouped = || nearest_codes_grouped(z.clone(), books.clone(), false).expect("vq");
            let separate = || -> Vec<_> {
                (0..groups)
                    .map(|g| {
                        let part =
                            |t: &Tensor<3>, n: usize| t.clone().narrow(0, g, 1).reshape([n, dim]);
                        nearest_codes(part(&z, rows), part(&books, codes), false).expect("vq")
                    })
                    .collect()
            };
            let t_grouped = median_seconds(device, runs, grouped);
            let t_separate = median_seconds(device, runs, separate);
            let same = grouped().indices.try_into_vec_as::<i64>().unwrap()
                == separate()
                    .into_iter()
                    .flat_map(|n| n.indices.try_into_vec_as::<i64>().unwrap())
                    .collect::<Vec<_>>();
            println!(
                "| {rows} | {codes} | {:.2} | {:.2} | {:.2}× | {same} |",
                t_grouped * 1e3,
                t_separate * 1e3,
                t_separate / t_grouped
            );
        }
    }
}

fn main() {
    let device = Device::wgpu(DeviceKind::DefaultDevice);
    println!("device: {device:?}");
    let runs = list("DELTAVLA_BENCH_RUNS", &[3])[0].max(1);
    let batch = 1;
    let heads = list("DELTAVLA_BENCH_HEADS", &[4])[0].max(1);
    let only = std::env::var("DELTAVLA_BENCH_ONLY").ok();
    if only.as_deref() != Some("vq") {
        attention_bench(&device, batch, heads, runs);
    }
    if only.as_deref() != Some("attention") {
        vq_bench(&device, runs);
        vq_grouped_bench(&device, runs);
    }
}
