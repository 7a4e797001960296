//! The motion stage: where things move. The main camera's frames are resized to the tracking resolution
//! (WGSL preprocessing kernel), query points on a regular grid are tracked from each frame t to
//! t' = min(t + gap, last) by a `PointTracker`, and a binary mask marks grid cells whose (pooled) displacement
//! magnitude exceeds τ. Raw displacement and visibility are stored too, so τ can change without re-tracking.
//!
//! Defaults follow DreamVLA's working scripts: 224×224 frames, a point every 8 px (28×28 = 784 points), gap 3,
//! 2×2 pooling to 14×14 cells, τ = 1 px in the resized frame.

use deltavla_kernels::preprocess::{CotrackerPreprocess, ValueRange};
use deltavla_kernels::tracking::LucasKanade;
use deltavla_kernels::{Engine, FrameBatch};
use serde_json::json;

use deltavla_core::schema::column::{
    MOTION_DISPLACEMENT, MOTION_MASK, MOTION_TARGET_FRAME, MOTION_VISIBLE,
    MOTION_WRIST_DISPLACEMENT, MOTION_WRIST_MASK, MOTION_WRIST_VISIBLE,
};

use crate::dag::{
    ColumnSpec, Element, Producer, Stage, StageContext, StageInput, StageOutput, Upstream,
};
use crate::episode::{Episode, MAIN_CAMERA, WRIST_CAMERA};
use crate::error::{PipelineError, Result};
use crate::stages::cotracker::CotrackerTracker;
use crate::stages::{Planned, StageSetup};
use deltavla_models::COTRACKER_CONFIG_FILE;

/// Something that tracks query points between frame pairs: the weight-free Lucas–Kanade tracker now,
/// CoTracker3 once it is ported. The tracker reports its own provenance; the motion stage records it.
pub trait PointTracker: Sync {
    /// Name recorded as the producer of the motion columns.
    fn name(&self) -> String;
    fn params(&self) -> serde_json::Value;
    /// Licence of the tracker and its weights, recorded with the motion columns.
    fn licence(&self) -> String;
    /// SHA-256 of the tracker's weights, if it has any (part of the cache key).
    fn weights_sha256(&self) -> Option<String> {
        None
    }
    /// Whether the tracker's weights are random test values (its columns are then not labels).
    fn random_test_weights(&self) -> bool {
        false
    }
    /// Displacements `[pairs × queries]` and visibility of the query points (pixels of the tracking
    /// resolution) in `frames` once `resize` has brought them to the tracking resolution (RGB, 0..255).
    /// The tracker runs the resize where its own computation runs, so on a GPU the resized frames stay there.
    fn track(
        &self,
        engine: Engine<'_>,
        resize: &CotrackerPreprocess,
        frames: &FrameBatch<'_>,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<(Vec<[f32; 2]>, Vec<bool>)>;
}

impl PointTracker for LucasKanade {
    fn name(&self) -> String {
        "pyramidal Lucas-Kanade grid tracker (deltavla, weight-free)".to_string()
    }

    fn licence(&self) -> String {
        "Apache-2.0 (deltavla's own tracker; no model weights)".to_string()
    }

    fn params(&self) -> serde_json::Value {
        json!({
            "levels": self.levels,
            "radius": self.radius,
            "iterations": self.iterations,
            "epsilon": self.epsilon,
            "min_eigen": self.min_eigen,
            "max_residual": self.max_residual,
        })
    }

    fn track(
        &self,
        engine: Engine<'_>,
        resize: &CotrackerPreprocess,
        frames: &FrameBatch<'_>,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<(Vec<[f32; 2]>, Vec<bool>)> {
        let tracks = self.run_on_frames(engine, resize, frames, pairs, queries)?;
        Ok((tracks.displacement, tracks.visible))
    }
}

/// What the last `gap` frames of an episode, which have no frame `gap` ahead, are tracked to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MotionEnd {
    /// Track to the last frame (a shorter gap).
    Clamp,
    /// No tracking: zero displacement, no visible point, no motion (DreamVLA's zero padding).
    Zero,
}

#[derive(Debug, Clone, PartialEq)]
pub struct MotionParams {
    /// Side of the square tracking resolution.
    pub resolution: usize,
    /// Grid spacing of the query points (pixels of the tracking resolution).
    pub grid_step: usize,
    /// Frames between t and its target t + gap.
    pub gap: usize,
    /// τ: a cell moves when its mean displacement magnitude exceeds this (pixels of the tracking resolution).
    pub threshold_px: f32,
    /// Grid points pooled per cell side before thresholding.
    pub pool: usize,
    /// The episode's end: clamp the target, or zero the last `gap` frames.
    pub end: MotionEnd,
    /// Track the wrist camera too (its own displacement, visibility and mask columns).
    pub wrist: bool,
}

impl Default for MotionParams {
    fn default() -> Self {
        MotionParams {
            resolution: 224,
            grid_step: 8,
            gap: 3,
            threshold_px: 1.0,
            pool: 2,
            end: MotionEnd::Clamp,
            wrist: false,
        }
    }
}

impl MotionParams {
    pub fn grid_side(&self) -> usize {
        self.resolution / self.grid_step
    }

    pub fn cells_side(&self) -> usize {
        self.grid_side() / self.pool
    }

    /// Query points at the centre of each grid step, row-major.
    pub fn queries(&self) -> Vec<[f32; 2]> {
        let half = self.grid_step as f32 / 2.0;
        let side = self.grid_side();
        (0..side)
            .flat_map(|gy| (0..side).map(move |gx| (gx, gy)))
            .map(|(gx, gy)| {
                [
                    gx as f32 * self.grid_step as f32 + half,
                    gy as f32 * self.grid_step as f32 + half,
                ]
            })
            .collect()
    }

    /// The binary cell mask of one frame from its grid displacements: per `pool × pool` block, the mean
    /// magnitude over visible points (no visible point: not moving) compared with τ.
    pub fn mask(&self, displacement: &[[f32; 2]], visible: &[bool], threshold_px: f32) -> Vec<u8> {
        let (side, cells) = (self.grid_side(), self.cells_side());
        let mut mask = vec![0u8; cells * cells];
        for cy in 0..cells {
            for cx in 0..cells {
                let (mut sum, mut count) = (0f32, 0u32);
                for py in 0..self.pool {
                    for px in 0..self.pool {
                        let i = (cy * self.pool + py) * side + cx * self.pool + px;
                        if visible[i] {
                            sum += (displacement[i][0] * displacement[i][0]
                                + displacement[i][1] * displacement[i][1])
                                .sqrt();
                            count += 1;
                        }
                    }
                }
                mask[cy * cells + cx] = u8::from(count > 0 && sum / count as f32 > threshold_px);
            }
        }
        mask
    }
}

pub struct MotionStage<T: PointTracker> {
    pub params: MotionParams,
    pub tracker: T,
}

/// Which point tracker labels motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TrackerChoice {
    /// CoTracker3 when its weights are in --weights, else Lucas–Kanade.
    Auto,
    /// CoTracker3 (the paper's labels); its weights must be in --weights.
    Cotracker3,
    /// The weight-free pyramidal Lucas–Kanade tracker.
    Lk,
}

impl<T: PointTracker + ?Sized> PointTracker for Box<T> {
    fn name(&self) -> String {
        (**self).name()
    }
    fn params(&self) -> serde_json::Value {
        (**self).params()
    }
    fn licence(&self) -> String {
        (**self).licence()
    }
    fn weights_sha256(&self) -> Option<String> {
        (**self).weights_sha256()
    }
    fn random_test_weights(&self) -> bool {
        (**self).random_test_weights()
    }
    fn track(
        &self,
        engine: Engine<'_>,
        resize: &CotrackerPreprocess,
        frames: &FrameBatch<'_>,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<(Vec<[f32; 2]>, Vec<bool>)> {
        (**self).track(engine, resize, frames, pairs, queries)
    }
}

/// The registry's entry: motion always runs, with CoTracker3 or the weight-free tracker (`--tracker`).
pub(crate) fn plan(setup: &StageSetup<'_>) -> Result<Planned> {
    let cotracker = match (setup.tracker, setup.weights) {
        (TrackerChoice::Lk, _) => None,
        (_, Some(dir)) => CotrackerTracker::from_weights_dir(
            dir,
            setup.model_device.clone(),
            setup.model_device_name,
        )?,
        (_, None) => None,
    };
    let tracker: Box<dyn PointTracker> = match (setup.tracker, cotracker) {
        (_, Some(cotracker)) => Box::new(cotracker),
        (TrackerChoice::Cotracker3, None) => {
            return Err(PipelineError::Other(format!(
            "--tracker cotracker3 needs CoTracker3 weights in --weights ({}: scaled_offline.pth, \
                 baseline_offline.pth, their .safetensors, or {COTRACKER_CONFIG_FILE})",
            setup
                .weights
                .map(|d| d.display().to_string())
                .unwrap_or_else(|| "no --weights given".into())
        )))
        }
        (choice, None) => {
            if choice == TrackerChoice::Auto && setup.weights.is_some() {
                tracing::info!(
                    "motion: no CoTracker3 weights in --weights; using the Lucas-Kanade tracker"
                );
            }
            Box::new(LucasKanade::default())
        }
    };
    Ok(Planned::Runs(Box::new(MotionStage {
        params: setup.motion.clone(),
        tracker,
    })))
}

/// A motion column's meaning, marked when the tracker's weights are random test values.
fn meaning(random: bool, label: &'static str, marked: &'static str) -> &'static str {
    if random {
        marked
    } else {
        label
    }
}

impl<T: PointTracker> Stage for MotionStage<T> {
    fn name(&self) -> &'static str {
        "motion"
    }

    fn version(&self) -> u32 {
        1
    }

    fn params(&self) -> serde_json::Value {
        let mut params = json!({
            "resolution": self.params.resolution,
            "resize": "bilinear, align_corners=True (CoTracker preprocessing kernel)",
            "grid_step": self.params.grid_step,
            "query_points": "grid cell centres",
            "gap": self.params.gap,
            "target": match self.params.end {
                MotionEnd::Clamp => "min(t + gap, last frame)",
                MotionEnd::Zero => "t + gap; the last gap frames are not tracked (zero displacement, not visible)",
            },
            "threshold_px": self.params.threshold_px,
            "pool": self.params.pool,
            "camera": MAIN_CAMERA,
            "tracker": self.tracker.name(),
            "tracker_params": self.tracker.params(),
        });
        // Recorded only when used, so the main camera's labels keep their keys.
        if self.params.wrist {
            params["cameras"] = json!([MAIN_CAMERA, WRIST_CAMERA]);
        }
        params
    }

    fn inputs(&self) -> Vec<StageInput> {
        if self.params.wrist {
            vec![
                StageInput::Camera(MAIN_CAMERA),
                StageInput::Camera(WRIST_CAMERA),
            ]
        } else {
            vec![StageInput::Camera(MAIN_CAMERA)]
        }
    }

    fn producer(&self) -> Producer {
        Producer {
            name: self.tracker.name(),
            licence: self.tracker.licence(),
            weights_sha256: self.tracker.weights_sha256(),
        }
    }

    fn columns_for(&self, _episode: &Episode) -> Vec<ColumnSpec> {
        let (side, cells) = (self.params.grid_side(), self.params.cells_side());
        let random = self.tracker.random_test_weights();
        let mut columns = vec![
            ColumnSpec {
                name: MOTION_DISPLACEMENT,
                element: Element::F32,
                shape: vec![side * side, 2],
                meaning: meaning(
                    random,
                    "(dx, dy) of each grid query point from frame t to its target frame, pixels of the tracking resolution",
                    "RANDOM TEST WEIGHTS, NOT A LABEL: (dx, dy) from a tracker with random weights",
                ),
            },
            ColumnSpec {
                name: MOTION_VISIBLE,
                element: Element::U8,
                shape: vec![side * side],
                meaning: meaning(
                    random,
                    "1 where the tracker followed the point reliably",
                    "RANDOM TEST WEIGHTS, NOT A LABEL: visibility from a tracker with random weights",
                ),
            },
            ColumnSpec {
                name: MOTION_MASK,
                element: Element::U8,
                shape: vec![cells, cells],
                meaning: meaning(
                    random,
                    "1 where the pooled displacement magnitude exceeds threshold_px",
                    "RANDOM TEST WEIGHTS, NOT A LABEL: motion mask from a tracker with random weights",
                ),
            },
            ColumnSpec {
                name: MOTION_TARGET_FRAME,
                element: Element::U32,
                shape: vec![],
                meaning: "the frame the displacement points to: min(t + gap, last)",
            },
        ];
        if self.params.wrist {
            columns.extend([
                ColumnSpec {
                    name: MOTION_WRIST_DISPLACEMENT,
                    element: Element::F32,
                    shape: vec![side * side, 2],
                    meaning: meaning(
                        random,
                        "the wrist camera's (dx, dy) of each grid query point to the target frame",
                        "RANDOM TEST WEIGHTS, NOT A LABEL: wrist (dx, dy) from a tracker with random weights",
                    ),
                },
                ColumnSpec {
                    name: MOTION_WRIST_VISIBLE,
                    element: Element::U8,
                    shape: vec![side * side],
                    meaning: meaning(
                        random,
                        "the wrist camera's visibility of each grid query point",
                        "RANDOM TEST WEIGHTS, NOT A LABEL: wrist visibility from a tracker with random weights",
                    ),
                },
                ColumnSpec {
                    name: MOTION_WRIST_MASK,
                    element: Element::U8,
                    shape: vec![cells, cells],
                    meaning: meaning(
                        random,
                        "the wrist camera's motion mask",
                        "RANDOM TEST WEIGHTS, NOT A LABEL: wrist motion mask from a tracker with random weights",
                    ),
                },
            ]);
        }
        columns
    }

    fn run(
        &self,
        context: &StageContext<'_>,
        episode: &Episode,
        _upstream: &Upstream<'_>,
    ) -> Result<StageOutput> {
        let p = &self.params;
        if p.grid_step == 0
            || p.pool == 0
            || p.grid_side() == 0
            || !p.grid_side().is_multiple_of(p.pool)
        {
            return Err(PipelineError::Other(format!(
                "invalid motion parameters {p:?}"
            )));
        }
        let main = self.track_camera(context, episode, MAIN_CAMERA)?;
        let mut output = StageOutput::default();
        main.push(
            &mut output,
            [MOTION_DISPLACEMENT, MOTION_VISIBLE, MOTION_MASK],
            p.cells_side(),
        );
        output.push_u32(
            MOTION_TARGET_FRAME,
            vec![episode.frames],
            &main.pairs.iter().map(|p| p.1).collect::<Vec<_>>(),
        );
        if p.wrist {
            self.track_camera(context, episode, WRIST_CAMERA)?.push(
                &mut output,
                [
                    MOTION_WRIST_DISPLACEMENT,
                    MOTION_WRIST_VISIBLE,
                    MOTION_WRIST_MASK,
                ],
                p.cells_side(),
            );
        }
        Ok(output)
    }
}

/// One camera's tracks: the frame pairs, displacement and visibility per pair and query, and the mask.
struct CameraTracks {
    pairs: Vec<(u32, u32)>,
    displacement: Vec<[f32; 2]>,
    visible: Vec<bool>,
    mask: Vec<u8>,
}

impl CameraTracks {
    /// Pushes the displacement, visibility and mask columns under `names`, in that order.
    fn push(&self, output: &mut StageOutput, names: [&'static str; 3], cells: usize) {
        let frames = self.pairs.len();
        let q = self.visible.len() / frames.max(1);
        let flat: Vec<f32> = self.displacement.iter().flat_map(|d| *d).collect();
        output.push_f32(names[0], vec![frames, q, 2], &flat);
        output.push_u8(
            names[1],
            vec![frames, q],
            self.visible.iter().map(|&v| u8::from(v)).collect(),
        );
        output.push_u8(names[2], vec![frames, cells, cells], self.mask.clone());
    }
}

impl<T: PointTracker> MotionStage<T> {
    /// Tracks the grid through `camera`'s frames from each t to its target.
    fn track_camera(
        &self,
        context: &StageContext<'_>,
        episode: &Episode,
        name: &str,
    ) -> Result<CameraTracks> {
        let p = &self.params;
        let camera = episode.camera(name).ok_or_else(|| {
            PipelineError::input(
                &episode.source_path,
                Some(&episode.key),
                format!("no '{name}' camera, which the motion stage tracks"),
            )
        })?;
        let batch = FrameBatch::new(
            "motion",
            episode.frames,
            camera.height,
            camera.width,
            &camera.pixels,
        )?;
        let resize = CotrackerPreprocess {
            height: p.resolution,
            width: p.resolution,
            range: ValueRange::Raw255,
        };
        let last = episode.frames as u32 - 1;
        let pairs: Vec<(u32, u32)> = (0..episode.frames as u32)
            .map(|t| (t, (t + p.gap as u32).min(last)))
            .collect();
        let queries = p.queries();
        // With `--motion-end zero`, frames without a frame `gap` ahead are not tracked.
        let tracked = match p.end {
            MotionEnd::Clamp => pairs.len(),
            MotionEnd::Zero => episode.frames.saturating_sub(p.gap),
        };
        let (mut displacement, mut visible) =
            self.tracker
                .track(context.engine, &resize, &batch, &pairs[..tracked], &queries)?;
        displacement.resize(pairs.len() * queries.len(), [0.0, 0.0]);
        visible.resize(pairs.len() * queries.len(), false);
        let pairs: Vec<(u32, u32)> = pairs
            .iter()
            .enumerate()
            .map(|(i, &(t, target))| if i < tracked { (t, target) } else { (t, t) })
            .collect();
        let q = queries.len();
        let mut mask = Vec::with_capacity(episode.frames * p.cells_side() * p.cells_side());
        for t in 0..episode.frames {
            mask.extend(p.mask(
                &displacement[t * q..(t + 1) * q],
                &visible[t * q..(t + 1) * q],
                p.threshold_px,
            ));
        }
        Ok(CameraTracks {
            pairs,
            displacement,
            visible,
            mask,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_and_mask_follow_the_parameters() {
        let p = MotionParams::default();
        let q = p.queries();
        assert_eq!(q.len(), 784);
        assert_eq!(q[0], [4.0, 4.0]);
        assert_eq!(q[29], [12.0, 12.0]);
        let mut displacement = vec![[0.0f32, 0.0]; 784];
        let visible = vec![true; 784];
        // Move the four points of cell (1, 0) by 1.5 px: only that cell is set.
        for i in [2, 3, 30, 31] {
            displacement[i] = [1.5, 0.0];
        }
        let mask = p.mask(&displacement, &visible, 1.0);
        assert_eq!(mask.len(), 196);
        assert_eq!(mask.iter().map(|&m| m as usize).sum::<usize>(), 1);
        assert_eq!(mask[1], 1);
        // Invisible points do not count as moving.
        let hidden = vec![false; 784];
        assert!(p.mask(&displacement, &hidden, 1.0).iter().all(|&m| m == 0));
    }

    /// `--motion-end zero`: the last `gap` frames of every episode are untracked — no visible point, no
    /// motion, the frame itself as target — while the others are tracked `gap` ahead; the card says so.
    #[test]
    fn zero_end_leaves_the_last_gap_frames_untracked() {
        use arrow_array::{Array, FixedSizeListArray, UInt32Array, UInt8Array};
        use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

        let out = std::env::temp_dir().join(format!("deltavla-motion-end-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let params = MotionParams {
            end: MotionEnd::Zero,
            ..MotionParams::default()
        };
        crate::run::run(&crate::run::sample_options(&out, params.clone())).unwrap();
        let manifest = deltavla_core::ShardManifest::load(&out).unwrap();
        // (episode, frame, target, any point visible) of every row.
        let mut rows = Vec::new();
        for shard in &manifest.shards {
            let file = std::fs::File::open(out.join(&shard.file)).unwrap();
            for batch in ParquetRecordBatchReaderBuilder::try_new(file)
                .unwrap()
                .build()
                .unwrap()
            {
                let batch = batch.unwrap();
                let column = |name: &str| batch.column_by_name(name).unwrap().clone();
                let episode = column("episode_index");
                let episode = episode.as_any().downcast_ref::<UInt32Array>().unwrap();
                let frame = column("frame_index");
                let frame = frame.as_any().downcast_ref::<UInt32Array>().unwrap();
                let target = column(MOTION_TARGET_FRAME);
                let target = target.as_any().downcast_ref::<UInt32Array>().unwrap();
                let visible = column(MOTION_VISIBLE);
                let visible = visible
                    .as_any()
                    .downcast_ref::<FixedSizeListArray>()
                    .unwrap();
                for row in 0..batch.num_rows() {
                    let seen = visible.value(row);
                    let seen = seen.as_any().downcast_ref::<UInt8Array>().unwrap();
                    rows.push((
                        episode.value(row),
                        frame.value(row),
                        target.value(row),
                        seen.values().contains(&1),
                    ));
                }
            }
        }
        let mut untracked = 0;
        for &(episode, frame, target, any_visible) in &rows {
            let frames = rows.iter().filter(|r| r.0 == episode).count() as u32;
            if frame + params.gap as u32 >= frames {
                assert_eq!(target, frame, "episode {episode} frame {frame}");
                assert!(
                    !any_visible,
                    "episode {episode} frame {frame}: untracked points are not visible"
                );
                untracked += 1;
            } else {
                assert_eq!(target, frame + params.gap as u32);
            }
        }
        assert_eq!(
            untracked,
            params.gap
                * manifest
                    .shards
                    .iter()
                    .map(|s| s.episodes.len())
                    .sum::<usize>()
        );
        let card = crate::card::read_card_json(&out);
        let motion = crate::card::stage_record(&card, "motion");
        assert!(motion["params"]["target"]
            .as_str()
            .unwrap()
            .contains("not tracked"));
        std::fs::remove_dir_all(&out).unwrap();
    }

    /// With the wrist camera tracked too, the shards carry its displacement, visibility and mask beside the
    /// main camera's, from its own frames; the card records both cameras.
    #[test]
    fn the_wrist_camera_gets_its_own_motion_columns() {
        use arrow_array::{Array, FixedSizeListArray, Float32Array};
        use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

        let out =
            std::env::temp_dir().join(format!("deltavla-motion-wrist-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let params = MotionParams {
            wrist: true,
            ..MotionParams::default()
        };
        crate::run::run(&crate::run::sample_options(&out, params.clone())).unwrap();
        let manifest = deltavla_core::ShardManifest::load(&out).unwrap();
        let (mut rows, mut differing) = (0, 0);
        for shard in &manifest.shards {
            let file = std::fs::File::open(out.join(&shard.file)).unwrap();
            for batch in ParquetRecordBatchReaderBuilder::try_new(file)
                .unwrap()
                .build()
                .unwrap()
            {
                let batch = batch.unwrap();
                let list = |name: &str| {
                    batch
                        .column_by_name(name)
                        .unwrap_or_else(|| panic!("no column {name}"))
                        .as_any()
                        .downcast_ref::<FixedSizeListArray>()
                        .unwrap()
                        .clone()
                };
                let (main, wrist) = (list(MOTION_DISPLACEMENT), list(MOTION_WRIST_DISPLACEMENT));
                assert_eq!(wrist.value_length(), main.value_length());
                assert_eq!(
                    list(MOTION_WRIST_MASK).value_length() as usize,
                    params.cells_side().pow(2)
                );
                for row in 0..batch.num_rows() {
                    let (a, b) = (main.value(row), wrist.value(row));
                    let a = a.as_any().downcast_ref::<Float32Array>().unwrap();
                    let b = b.as_any().downcast_ref::<Float32Array>().unwrap();
                    differing += usize::from(a.values() != b.values());
                    rows += 1;
                }
            }
        }
        assert!(
            differing * 2 > rows,
            "the wrist tracks equal the main camera's in {} of {rows} rows",
            rows - differing
        );
        let card = crate::card::read_card_json(&out);
        let motion = crate::card::stage_record(&card, "motion");
        assert_eq!(
            motion["params"]["cameras"],
            json!([MAIN_CAMERA, WRIST_CAMERA])
        );
        assert_eq!(
            card["columns"][MOTION_WRIST_MASK]["provenance"]["stage"],
            "motion"
        );
        std::fs::remove_dir_all(&out).unwrap();
    }
}
