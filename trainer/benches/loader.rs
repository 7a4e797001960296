//! The streaming loader on a synthetic LIBERO-sized shard set: index time, samples/s with 1 and 2 reader
//! threads, and the ratio against what a training step consumes (steps timed in the same invocation on the
//! same shards). The shard set is generated into a temporary directory (never committed): LIBERO-Spatial's
//! size by default (500 episodes × 124 frames = 62,000 frames at 128², one shard per 50 episodes).
//!
//! `cargo bench -p deltavla-trainer --bench loader [-- --episodes N --frames F --batches B]`

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::{ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, RecordBatch};
use arrow_array::{StringArray, UInt32Array, UInt8Array};
use arrow_schema::{DataType, Field, Schema};
use deltavla_core::schema::{camera, column, metadata, CREATED_BY, SCHEMA_VERSION};
use deltavla_core::{ShardEntry, ShardManifest};
use deltavla_trainer::data::{
    read_episode, DatasetIndex, FrameSize, LoaderPosition, Prefetcher, SampleStream, StreamShape,
    Wanted,
};
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;

const SIZE: usize = 128;
const CELLS: usize = 14;

#[path = "../../benches/support/flags.rs"]
mod flags;
use flags::flag;

/// A smooth synthetic frame (PNG compresses it as it would a rendered scene, not as noise).
fn frame_png(episode: usize, t: usize) -> Vec<u8> {
    let image = image::RgbImage::from_fn(SIZE as u32, SIZE as u32, |x, y| {
        let (x, y) = (x as usize, y as usize);
        let moving = (x + 2 * t) % SIZE < 24 && (y + episode) % SIZE < 24;
        if moving {
            image::Rgb([220, 40, 40])
        } else {
            image::Rgb([(x * 2) as u8, (y * 2) as u8, ((episode * 7) % 256) as u8])
        }
    });
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
    bytes
}

fn list(values: ArrayRef, inner: DataType, n: usize) -> FixedSizeListArray {
    FixedSizeListArray::new(
        Arc::new(Field::new("item", inner, false)),
        n as i32,
        values,
        None,
    )
}

/// One shard of `episodes` in the shard schema (the columns the trainer reads), one row group each.
fn write_shard(
    path: &Path,
    episodes: std::ops::Range<usize>,
    frames: usize,
    gap: usize,
) -> ShardEntry {
    let item = |t: DataType| Arc::new(Field::new("item", t, false));
    let fields = vec![
        Field::new(column::EPISODE_INDEX, DataType::UInt32, false),
        Field::new(column::EPISODE_KEY, DataType::Utf8, false),
        Field::new(column::INSTRUCTION, DataType::Utf8, false),
        Field::new(
            column::ACTION,
            DataType::FixedSizeList(item(DataType::Float32), 7),
            false,
        ),
        Field::new(column::image(camera::MAIN), DataType::Binary, false),
        Field::new(
            column::MOTION_MASK,
            DataType::FixedSizeList(item(DataType::UInt8), (CELLS * CELLS) as i32),
            false,
        ),
        Field::new(column::MOTION_TARGET_FRAME, DataType::UInt32, false),
    ];
    let meta: std::collections::HashMap<String, String> = [(
        metadata::SCHEMA_VERSION.to_string(),
        SCHEMA_VERSION.to_string(),
    )]
    .into();
    let schema = Arc::new(Schema::new(fields).with_metadata(meta));
    let properties = WriterProperties::builder()
        .set_created_by(CREATED_BY.to_string())
        .build();
    let mut bytes = Vec::new();
    let mut writer = ArrowWriter::try_new(&mut bytes, schema.clone(), Some(properties)).unwrap();
    for e in episodes.clone() {
        let task = e % 10;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(UInt32Array::from(vec![e as u32; frames])),
            Arc::new(StringArray::from(vec![format!("demo_{e}"); frames])),
            Arc::new(StringArray::from(vec![
                format!(
                    "pick up object {task} and place it in the basket"
                );
                frames
            ])),
            Arc::new(list(
                Arc::new(Float32Array::from_iter_values(
                    (0..frames * 7).map(|i| (i % 13) as f32 / 13.0),
                )),
                DataType::Float32,
                7,
            )),
            Arc::new(BinaryArray::from_iter_values(
                (0..frames).map(|t| frame_png(e, t)),
            )),
            Arc::new(list(
                Arc::new(UInt8Array::from_iter_values(
                    (0..frames * CELLS * CELLS).map(|i| (i % 5 == 0) as u8),
                )),
                DataType::UInt8,
                CELLS * CELLS,
            )),
            Arc::new(UInt32Array::from_iter_values(
                (0..frames).map(|t| (t + gap).min(frames - 1) as u32),
            )),
        ];
        writer
            .write(&RecordBatch::try_new(schema.clone(), columns).unwrap())
            .unwrap();
        writer.flush().unwrap();
    }
    writer.close().unwrap();
    std::fs::write(path, &bytes).unwrap();
    ShardEntry {
        file: path.file_name().unwrap().to_string_lossy().into_owned(),
        sha256: deltavla_core::hashing::sha256_hex(&bytes),
        rows: episodes.len() * frames,
        episodes: episodes.map(|e| e as u32).collect(),
        key: String::new(),
        column_sha256: BTreeMap::new(),
    }
}

fn generate(dir: &Path, episodes: usize, frames: usize) {
    std::fs::create_dir_all(dir).unwrap();
    let per_shard = 50;
    let shards = (0..episodes.div_ceil(per_shard))
        .map(|s| {
            let range = s * per_shard..((s + 1) * per_shard).min(episodes);
            write_shard(&dir.join(format!("shard-{s:05}.parquet")), range, frames, 3)
        })
        .collect();
    ShardManifest {
        schema_version: SCHEMA_VERSION,
        shards,
    }
    .store(dir)
    .unwrap();
}

fn main() {
    let (episodes, frames) = (flag("--episodes", 500), flag("--frames", 124));
    let batches = flag("--batches", 200);
    let batch_size = 64;
    let dir: PathBuf =
        std::env::temp_dir().join(format!("deltavla-loader-bench-{episodes}x{frames}"));
    if ShardManifest::load(&dir).is_err() {
        let started = Instant::now();
        generate(&dir, episodes, frames);
        println!(
            "generated {episodes} episodes × {frames} frames at {SIZE}² in {:.1} s ({})",
            started.elapsed().as_secs_f64(),
            dir.display()
        );
    }
    let started = Instant::now();
    let index = Arc::new(DatasetIndex::open(std::slice::from_ref(&dir)).unwrap());
    println!(
        "index: {} episodes, {} frames in {:.2} s (SHA-256 of every shard + the small columns)",
        index.episodes.len(),
        index.episodes.iter().map(|e| e.frames).sum::<usize>(),
        started.elapsed().as_secs_f64()
    );
    let episodes_list = Arc::new(index.episodes.clone());
    let stream = Arc::new(SampleStream::new(
        episodes_list.iter().map(|e| e.frames).collect(),
        episodes_list.iter().map(|_| vec![1u32; 16]).collect(),
        StreamShape {
            batch_size,
            seed: 0,
            window: 8,
            gap: 8,
            chunk: 8,
            action_dim: 7,
        },
    ));
    let mut rates = Vec::new();
    for threads in [1, 2] {
        let (index, list) = (Arc::clone(&index), Arc::clone(&episodes_list));
        let wanted = Wanted {
            state: false,
            wrist: false,
            labels: true,
            actions: true,
            future_labels: false,
        };
        let loader = Arc::new(move |i: usize| {
            read_episode(&index, &list[i], FrameSize::bilinear(SIZE), wanted)
        });
        let mut prefetch = Prefetcher::start(
            Arc::clone(&stream),
            loader,
            LoaderPosition::default(),
            threads,
            4,
        );
        prefetch.next_batch().unwrap();
        let start = Instant::now();
        for _ in 0..batches {
            prefetch.next_batch().unwrap();
        }
        let rate = (batches * batch_size) as f64 / start.elapsed().as_secs_f64();
        println!("loader, {threads} reader thread(s): {rate:>8.0} samples/s ({batch_size}-sample batches, frames t and t+8 at {SIZE}², actions and motion masks; shuffle window 8 episodes)");
        rates.push(rate);
    }
    println!("2 threads / 1 thread: {:.2}x", rates[1] / rates[0]);
    step_consumption(&dir, batch_size, rates[1]);
}

/// Times a few steps of each phase on the same shards (the default model at 128², CPU backend) and prints
/// how far ahead of each the loader is.
fn step_consumption(shards: &Path, batch_size: usize, loader_rate: f64) {
    let steps = flag("--steps", 4);
    let run =
        std::env::temp_dir().join(format!("deltavla-loader-bench-run-{}", std::process::id()));
    std::fs::create_dir_all(&run).unwrap();
    let manifest = run.join("m.toml");
    std::fs::write(
        &manifest,
        format!(
            "[data]\nshards = [\"{}\"]\nimage_size = {SIZE}\nchunk = 8\neval_episodes = 0\n\n\
             [train]\nbatch_size = {batch_size}\npwke_steps = {steps}\nlwvq_steps = {steps}\npolicy_steps = {steps}\n\n\
             [optimizer]\nwarmup_steps = 1\n\n\
             [output]\ncheckpoint_dir = \"{}\"\nlog_dir = \"{}\"\ncheckpoint_every = 1000\n",
            shards.display(),
            run.join("checkpoints").display(),
            run.join("logs").display()
        ),
    )
    .unwrap();
    let manifest = deltavla_trainer::Manifest::load(&manifest).unwrap();
    let index = DatasetIndex::open(&manifest.data.shards).unwrap();
    deltavla_trainer::train(manifest, index, 8, false).unwrap();
    for phase in ["pwke", "lwvq", "policy"] {
        let text =
            std::fs::read_to_string(run.join("logs").join(format!("{phase}.jsonl"))).unwrap();
        // The first step warms up; the median of the rest.
        let mut rates: Vec<f64> = text
            .lines()
            .skip(1)
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["samples_per_s"]
                    .as_f64()
                    .unwrap()
            })
            .collect();
        rates.sort_by(f64::total_cmp);
        let step = rates[rates.len() / 2];
        println!(
            "{phase} step (default model, {SIZE}², batch {batch_size}, CPU): {step:>8.1} samples/s; loader (2 threads) / step: {:.1}x",
            loader_rate / step
        );
    }
    if let Some(peak) = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(str::to_string)
        })
    {
        println!(
            "peak resident set of this process (both loader runs and the three phases over the whole set): {}",
            peak.trim_start_matches("VmHWM:").trim()
        );
    }
    std::fs::remove_dir_all(&run).unwrap();
}
