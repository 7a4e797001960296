//! Per-stage throughput of one run: frames each stage computed (not read from the cache), the time spent
//! computing them, and where it ran. Printed at the end of `prep run` and recorded in the data card's
//! `throughput` section — the one part of the card that describes this run rather than its output, so it is
//! the one part that differs between two runs of the same input.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::stages::StageSet;

/// One stage's counters (ingest included), shared by the episode tasks.
#[derive(Default)]
struct Clock {
    frames: AtomicUsize,
    cached_frames: AtomicUsize,
    nanos: AtomicU64,
}

/// The run's clocks: ingest first, then the stages in registry order.
pub(super) struct Throughput {
    started: Instant,
    clocks: Vec<Clock>,
}

/// Index of the ingest clock; stage `s` is `s + 1`.
pub(super) const INGEST: usize = 0;

impl Throughput {
    pub(super) fn new(stages: usize) -> Throughput {
        Throughput {
            started: Instant::now(),
            clocks: (0..=stages).map(|_| Clock::default()).collect(),
        }
    }

    /// `frames` computed by clock `index` in `elapsed`.
    pub(super) fn computed(&self, index: usize, frames: usize, elapsed: Duration) {
        if let Some(clock) = self.clocks.get(index) {
            clock.frames.fetch_add(frames, Ordering::Relaxed);
            let nanos = u64::try_from(elapsed.as_nanos()).unwrap_or(u64::MAX);
            clock.nanos.fetch_add(nanos, Ordering::Relaxed);
        }
    }

    /// `frames` of clock `index` read from the cache.
    pub(super) fn cached(&self, index: usize, frames: usize) {
        if let Some(clock) = self.clocks.get(index) {
            clock.cached_frames.fetch_add(frames, Ordering::Relaxed);
        }
    }

    /// One record per clock: name, where it ran, frames computed and cached, seconds of stage time (summed
    /// over the episodes, which run `jobs` at a time), frames per second of stage time, and the run's wall time.
    pub(super) fn to_json(&self, stages: &StageSet, engine: &str, jobs: usize) -> Value {
        let mut records = Vec::with_capacity(self.clocks.len());
        for (index, clock) in self.clocks.iter().enumerate() {
            let (name, device) = if index == INGEST {
                ("ingest".to_string(), "host".to_string())
            } else {
                let stage = &stages.stages[index - 1];
                let params = stage.params();
                // A model stage names its Burn device; the motion stage's tracker does when it is a model.
                let device = params["model_device"]
                    .as_str()
                    .or_else(|| params["tracker_params"]["model_device"].as_str())
                    .map_or_else(|| engine.to_string(), str::to_string);
                (stage.name().to_string(), device)
            };
            let frames = clock.frames.load(Ordering::Relaxed);
            let seconds = clock.nanos.load(Ordering::Relaxed) as f64 * 1e-9;
            records.push(json!({
                "stage": name,
                "device": device,
                "frames_computed": frames,
                "frames_cached": clock.cached_frames.load(Ordering::Relaxed),
                "stage_seconds": round3(seconds),
                "frames_per_second": (seconds > 0.0).then(|| round3(frames as f64 / seconds)),
            }));
        }
        json!({
            "note": "measured in this run: stage_seconds is the time spent in the stage summed over episodes, which run `jobs` at a time; cached frames were not recomputed",
            "jobs": jobs,
            "wall_seconds": round3(self.started.elapsed().as_secs_f64()),
            "stages": records,
        })
    }
}

fn round3(value: f64) -> f64 {
    (value * 1000.0).round() / 1000.0
}

/// The run's throughput as `prep: …` lines.
pub(super) fn log(throughput: &Value) {
    for record in throughput["stages"].as_array().into_iter().flatten() {
        let computed = record["frames_computed"].as_u64().unwrap_or(0);
        let cached = record["frames_cached"].as_u64().unwrap_or(0);
        let rate = match record["frames_per_second"].as_f64() {
            Some(rate) => format!(
                "{computed} frames in {:.2} s of stage time, {rate:.2} frames/s",
                record["stage_seconds"].as_f64().unwrap_or(0.0)
            ),
            None => format!("{computed} frames computed"),
        };
        tracing::info!(
            "throughput {}: {rate}{} on {}",
            record["stage"].as_str().unwrap_or("?"),
            if cached > 0 {
                format!(" ({cached} from the cache)")
            } else {
                String::new()
            },
            record["device"].as_str().unwrap_or("?")
        );
    }
}
