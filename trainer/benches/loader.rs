//! Samples/s of the training loader alone (shard read excluded): batch assembly with 1 and 2 prefetch
//! threads, same dataset, same run. `cargo bench -p deltavla-trainer --bench loader`

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::sync::Arc;
use std::time::Instant;

use deltavla_trainer::{Dataset, LoaderPosition, Prefetcher, TrainEpisode};

fn main() {
    let (frames, size) = (200, 64);
    let episodes: Vec<TrainEpisode> = (0..10)
        .map(|i| TrainEpisode {
            index: i,
            key: format!("episode {i}"),
            instruction: "put the black bowl on the plate".into(),
            frames,
            images: vec![0.5; frames * 3 * size * size],
            image_size: size,
            actions: vec![0.1; frames * 7],
            action_dim: 7,
            motion_mask: Some(vec![0.0; frames * 196]),
            mask_cells: 14,
            motion_gap: Some(3),
            depth: Some(vec![0.5; frames * 64]),
            semantics: Some(vec![0.0; frames * 256]),
            semantic_dim: 256,
        })
        .collect();
    let dataset = Arc::new(Dataset::new(episodes, 3, 8));
    let batches = 200;
    let batch_size = 64;
    let mut rates = Vec::new();
    for threads in [1, 2] {
        let mut prefetch = Prefetcher::start(
            Arc::clone(&dataset),
            LoaderPosition::default(),
            batch_size,
            0,
            threads,
            4,
        );
        prefetch.next_batch();
        let start = Instant::now();
        for _ in 0..batches {
            prefetch.next_batch().expect("batch");
        }
        let rate = (batches * batch_size) as f64 / start.elapsed().as_secs_f64();
        println!("loader, {threads} thread(s): {rate:>10.0} samples/s ({batch_size}-sample batches of 2 × 3×{size}² frames)");
        rates.push(rate);
    }
    println!("2 threads / 1 thread: {:.2}x", rates[1] / rates[0]);
}
