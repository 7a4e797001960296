//! Throughput of `prep run`'s stages on the embedded sample, measured in one process:
//! ingest (read + decode + validate), the motion stage on the wgpu device and on the CPU reference (same
//! frames, same run), and shard writing; plus bytes per frame of the shards.
//!
//! `cargo bench -p deltavla-pipeline --bench prep`

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::time::Instant;

use deltavla_kernels::tracking::LucasKanade;
use deltavla_kernels::{DeviceOptions, Engine, GpuDevice};
use deltavla_pipeline::{
    open_source, write_embedded_sample, Episode, MotionParams, MotionStage, SampleSpec, ShardInput,
    ShardLayout, Stage, StageContext, Upstream,
};

fn main() {
    let dir = std::env::temp_dir().join(format!("deltavla-bench-{}", std::process::id()));
    let spec = SampleSpec {
        lerobot_episodes: 4,
        hdf5_episodes: 4,
        ..SampleSpec::default()
    };
    let (lerobot, hdf5) = write_embedded_sample(&dir, &spec).expect("sample");
    let sources = [
        open_source(&lerobot).expect("lerobot"),
        open_source(&hdf5).expect("hdf5"),
    ];

    let start = Instant::now();
    let mut episodes: Vec<Episode> = Vec::new();
    for source in &sources {
        for r in source.episodes().expect("episodes") {
            let index = episodes.len() as u32;
            episodes.push(source.load(&r, index).expect("load"));
        }
    }
    let ingest = start.elapsed().as_secs_f64();
    let frames: usize = episodes.iter().map(|e| e.frames).sum();
    println!(
        "sample: {} episodes, {frames} frames of 128×128 (two cameras)",
        episodes.len()
    );
    println!(
        "ingest (parquet/HDF5 read, PNG decode, validate): {:>8.1} frames/s",
        frames as f64 / ingest
    );

    let gpu = GpuDevice::open(&DeviceOptions::default()).expect("a wgpu device");
    let motion = MotionStage {
        params: MotionParams::default(),
        tracker: LucasKanade::default(),
    };
    let time_motion = |engine: Engine<'_>| {
        let context = StageContext { engine };
        let upstream = Upstream::new(Vec::new());
        motion
            .run(&context, &episodes[0], &upstream)
            .expect("warm-up");
        let start = Instant::now();
        let outputs: Vec<_> = episodes
            .iter()
            .map(|e| motion.run(&context, e, &upstream).expect("motion"))
            .collect();
        (start.elapsed().as_secs_f64(), outputs)
    };
    let (gpu_seconds, outputs) = time_motion(Engine::Wgpu(&gpu));
    let (cpu_seconds, _) = time_motion(Engine::CpuReference);
    println!("device: {}", gpu.describe());
    println!(
        "motion (resize 224 + LK on 784 points): wgpu {:>8.1} frames/s, cpu-reference {:>8.1} frames/s, wgpu/cpu {:.2}x",
        frames as f64 / gpu_seconds,
        frames as f64 / cpu_seconds,
        cpu_seconds / gpu_seconds
    );

    let provenance = motion.provenance();
    let layout = ShardLayout {
        cameras: episodes[0].cameras.iter().map(|c| c.name.clone()).collect(),
        state_dim: 8,
        action_dim: 7,
        label_columns: motion
            .columns_for(&episodes[0])
            .into_iter()
            .map(|c| (c, provenance.clone()))
            .collect(),
        orientation: "upright".into(),
        engine: "wgpu".into(),
    };
    let input = ShardInput {
        episodes: episodes
            .iter()
            .zip(&outputs)
            .map(|(e, o)| (e, vec![o]))
            .collect(),
    };
    let start = Instant::now();
    let (bytes, _, rows) = layout.write(&input).expect("shard");
    let write = start.elapsed().as_secs_f64();
    println!(
        "shard write (PNG re-encode + zstd parquet): {:>8.1} frames/s",
        rows as f64 / write
    );
    println!(
        "shard size: {:.1} KiB/frame ({} bytes for {rows} frames: two 128² PNG frames, state, action, 784-point tracks, 14² mask)",
        bytes.len() as f64 / rows as f64 / 1024.0,
        bytes.len()
    );
    let raw_track_bytes = 784 * 2 * 4 + 784 + 196;
    println!(
        "raw size of the motion columns alone: {:.1} KiB/frame",
        raw_track_bytes as f64 / 1024.0
    );
    let _ = std::fs::remove_dir_all(&dir);
}
