//! What the data card says about the labels: motion statistics over every episode (and the mask's IoU
//! against the true motion of synthetic episodes), and thumbnails of the first episodes with the mask drawn.

use std::path::Path;

use deltavla_core::hashing::KeyHasher;
use deltavla_core::schema::column::{MOTION_DISPLACEMENT, MOTION_MASK, MOTION_VISIBLE};
use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::card::{self, MotionStatistics};
use crate::episode::MAIN_CAMERA;
use crate::error::{PipelineError, Result};
use crate::stages::motion::MotionParams;

use super::episode_task::Labelled;

/// Thumbnails the card shows.
pub(crate) const THUMBNAILS: usize = 4;

/// What the card says about the episodes written: statistics, thumbnails, content hashes and counts. A
/// plain run accumulates one for the whole output; a planned run keeps one per shard (in the shard's
/// completion record), and the merge adds them up in shard order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SummaryTotals {
    pub statistics: MotionStatistics,
    pub thumbnails: Vec<String>,
    /// (episode index, content hash) of every episode written, for the source's content hash.
    pub content_hashes: Vec<(u32, String)>,
    pub episodes: usize,
    pub frames: usize,
}

impl SummaryTotals {
    /// Adds the next shard's totals: the first [`THUMBNAILS`] thumbnails in shard order are kept.
    pub(crate) fn absorb(&mut self, shard: &SummaryTotals) {
        self.statistics.add(&shard.statistics);
        let room = THUMBNAILS.saturating_sub(self.thumbnails.len());
        self.thumbnails
            .extend(shard.thumbnails.iter().take(room).cloned());
        self.content_hashes
            .extend(shard.content_hashes.iter().cloned());
        self.episodes += shard.episodes;
        self.frames += shard.frames;
    }

    /// The content hash of everything written: every episode's content, by episode index.
    pub(crate) fn source_content_sha256(&self) -> String {
        let mut sorted = self.content_hashes.clone();
        sorted.sort();
        let mut hash = KeyHasher::new("deltavla.source.v1");
        for (index, content) in &sorted {
            hash.field(&index.to_le_bytes()).str(content);
        }
        hash.finish()
    }
}

/// The card's statistics and thumbnails, accumulated shard by shard.
pub(super) struct Summary<'a> {
    out: &'a Path,
    motion: &'a MotionParams,
    pub(super) totals: SummaryTotals,
}

impl<'a> Summary<'a> {
    pub(super) fn new(out: &'a Path, motion: &'a MotionParams) -> Self {
        Summary {
            out,
            motion,
            totals: SummaryTotals::default(),
        }
    }

    /// Adds one shard's episodes.
    pub(super) fn add_all(&mut self, shard: &[Labelled]) -> Result<()> {
        let totals = &mut self.totals;
        for labelled in shard {
            totals
                .content_hashes
                .push((labelled.episode.index, labelled.content_hash.clone()));
            totals.episodes += 1;
            totals.frames += labelled.episode.frames;
            accumulate(&mut totals.statistics, labelled, self.motion);
            if totals.thumbnails.len() < THUMBNAILS {
                let thumbnail = write_thumbnail(self.out, labelled, self.motion)?;
                totals.thumbnails.push(thumbnail);
            }
        }
        Ok(())
    }
}

fn motion_u8s<'l>(labelled: &'l Labelled, name: &str) -> &'l [u8] {
    labelled
        .column(name)
        .and_then(|o| o.u8s(name))
        .unwrap_or_default()
}

fn accumulate(statistics: &mut MotionStatistics, labelled: &Labelled, params: &MotionParams) {
    let mask = motion_u8s(labelled, MOTION_MASK);
    let visible = motion_u8s(labelled, MOTION_VISIBLE);
    let displacement = labelled
        .column(MOTION_DISPLACEMENT)
        .and_then(|o| o.f32s(MOTION_DISPLACEMENT))
        .unwrap_or_default();
    statistics.frames += labelled.episode.frames;
    statistics.cells += mask.len();
    statistics.cells_moving += mask.iter().filter(|&&m| m == 1).count();
    statistics.points += visible.len();
    for (i, &v) in visible.iter().enumerate() {
        if v == 1 {
            statistics.points_visible += 1;
            let (dx, dy) = (displacement[2 * i], displacement[2 * i + 1]);
            statistics.displacement_sum += f64::from((dx * dx + dy * dy).sqrt());
        }
    }
    if let (Some(truth), Some(camera)) = (
        &labelled.episode.true_motion,
        labelled.episode.camera(MAIN_CAMERA),
    ) {
        statistics.episodes_with_truth += 1;
        let cells = params.cells_side();
        let (h, w) = (camera.height, camera.width);
        for t in 0..labelled.episode.frames {
            let frame_truth = &truth[t * h * w..(t + 1) * h * w];
            let predicted = &mask[t * cells * cells..(t + 1) * cells * cells];
            for cy in 0..cells {
                for cx in 0..cells {
                    let (y0, y1) = (cy * h / cells, (cy + 1) * h / cells);
                    let (x0, x1) = (cx * w / cells, (cx + 1) * w / cells);
                    let total = (y1 - y0) * (x1 - x0);
                    let moving: usize = (y0..y1)
                        .map(|y| (x0..x1).filter(|&x| frame_truth[y * w + x] == 1).count())
                        .sum();
                    let truly = moving * 4 >= total && total > 0;
                    let said = predicted[cy * cells + cx] == 1;
                    statistics.true_intersection += usize::from(truly && said);
                    statistics.true_union += usize::from(truly || said);
                }
            }
        }
    }
}

fn write_thumbnail(out: &Path, labelled: &Labelled, params: &MotionParams) -> Result<String> {
    let camera = labelled
        .episode
        .camera(MAIN_CAMERA)
        .ok_or_else(|| PipelineError::Other("no main camera".into()))?;
    let t = labelled.episode.frames / 3;
    let cells = params.cells_side();
    let mask = motion_u8s(labelled, MOTION_MASK);
    let frame_mask = mask
        .get(t * cells * cells..(t + 1) * cells * cells)
        .unwrap_or_default();
    let png = card::thumbnail(
        camera.frame(t),
        camera.height,
        camera.width,
        frame_mask,
        cells,
    )?;
    let name = format!(
        "thumbnails/episode_{:06}_frame_{t:04}.png",
        labelled.episode.index
    );
    write_atomic(&out.join(&name), &png)?;
    Ok(name)
}
