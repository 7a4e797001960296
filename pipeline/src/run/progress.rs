//! Progress bars on stderr (when it is a terminal): episodes ingested and labelled per stage, with frames/s
//! and an ETA, and shards written.

use std::sync::atomic::{AtomicUsize, Ordering};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// One bar of a stage: episodes done out of the total, frames/s and ETA.
pub(super) struct StageBar {
    bar: ProgressBar,
    frames: AtomicUsize,
    start: std::time::Instant,
}

impl StageBar {
    /// One more episode of `frames` frames is done.
    pub(super) fn add(&self, frames: usize) {
        let total = self.frames.fetch_add(frames, Ordering::Relaxed) + frames;
        let seconds = self.start.elapsed().as_secs_f64().max(1e-3);
        self.bar
            .set_message(format!("{:.0} frames/s", total as f64 / seconds));
        self.bar.inc(1);
    }
}

pub(super) struct Progress {
    bars: MultiProgress,
    pub(super) ingest: StageBar,
    /// One bar per stage, in stage order.
    pub(super) stages: Vec<StageBar>,
    pub(super) shards: ProgressBar,
}

impl Progress {
    pub(super) fn new(enabled: bool, episodes: usize, stages: &[&str], shards: usize) -> Progress {
        let bars = if enabled {
            MultiProgress::new()
        } else {
            MultiProgress::with_draw_target(ProgressDrawTarget::hidden())
        };
        let bar = |name: &str, unit: &str, length: usize| {
            let bar = bars.add(ProgressBar::new(length as u64));
            let template =
                format!("{{prefix:>9}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}} eta {{eta}}");
            if let Ok(style) = ProgressStyle::with_template(&template) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar.set_prefix(name.to_string());
            bar
        };
        let stage = |name: &str| StageBar {
            bar: bar(name, "episodes", episodes),
            frames: AtomicUsize::new(0),
            start: std::time::Instant::now(),
        };
        Progress {
            ingest: stage("ingest"),
            stages: stages.iter().map(|name| stage(name)).collect(),
            shards: bar("shards", "shards", shards),
            bars,
        }
    }

    /// Removes the bars (at the end, or before an error is reported).
    pub(super) fn clear(&self) {
        let _ = self.bars.clear();
    }
}
