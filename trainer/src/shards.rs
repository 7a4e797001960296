//! Reading `prep` output for training: the shard manifest is checked (schema version, every file's SHA-256)
//! before anything is used; episodes come back with their frames decoded and resized to the model's image
//! size, and the label columns the shards have.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, BinaryArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray, UInt32Array,
    UInt8Array,
};
use deltavla_core::schema::{camera, column, metadata, parse_label_columns, LabelColumns};
use deltavla_core::{ManifestError, ShardManifest, ShardProblem, SCHEMA_VERSION};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::error::{Result, TrainError};

/// One episode as the trainer uses it.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainEpisode {
    pub index: u32,
    pub key: String,
    pub instruction: String,
    pub frames: usize,
    /// `frames × 3 × size × size`, values in [0, 1], planar.
    pub images: Vec<f32>,
    pub image_size: usize,
    /// `frames × action_dim`.
    pub actions: Vec<f32>,
    pub action_dim: usize,
    /// Motion masks, `frames × cells²` (0/1), when the shards have them.
    pub motion_mask: Option<Vec<f32>>,
    pub mask_cells: usize,
    /// The motion gap the shards were labelled with (from `motion.target_frame_index`).
    pub motion_gap: Option<usize>,
    /// Depth targets, `frames × DEPTH_CELLS²`: the relative inverse depth averaged over a `DEPTH_CELLS`²
    /// grid and divided by the frame's largest cell (Depth-Anything's scale is arbitrary per frame).
    pub depth: Option<Vec<f32>>,
    /// Semantic targets, `frames × semantic_dim`: the SAM features averaged over their grid.
    pub semantics: Option<Vec<f32>>,
    pub semantic_dim: usize,
}

/// Side of the grid the depth labels are pooled to for the PWKE depth decoder.
pub const DEPTH_CELLS: usize = 8;

/// `[H, W]` depth → `DEPTH_CELLS`² cell means, scaled so the largest is 1 (all-zero frames stay 0).
fn depth_targets(values: &[f32], height: usize, width: usize) -> Vec<f32> {
    let n = DEPTH_CELLS;
    let mut cells = vec![0f32; n * n];
    for cy in 0..n {
        let (y0, y1) = (
            cy * height / n,
            ((cy + 1) * height / n).max(cy * height / n + 1).min(height),
        );
        for cx in 0..n {
            let (x0, x1) = (
                cx * width / n,
                ((cx + 1) * width / n).max(cx * width / n + 1).min(width),
            );
            let mut sum = 0f64;
            for y in y0..y1 {
                for x in x0..x1 {
                    sum += f64::from(values[y * width + x]);
                }
            }
            cells[cy * n + cx] = (sum / ((y1 - y0) * (x1 - x0)).max(1) as f64) as f32;
        }
    }
    let max = cells.iter().cloned().fold(0f32, f32::max);
    if max > 0.0 {
        cells.iter_mut().for_each(|v| *v /= max);
    }
    cells
}

/// `[C, G, G]` features → the `C` channel means.
fn semantic_targets(values: &[f32], channels: usize) -> Vec<f32> {
    let per_channel = values.len() / channels.max(1);
    values
        .chunks_exact(per_channel.max(1))
        .map(|c| c.iter().sum::<f32>() / per_channel.max(1) as f32)
        .collect()
}

/// A float16 list column as one f32 vector per row.
fn f16_rows<'a>(
    batch: &'a RecordBatch,
    name: &str,
    path: &Path,
) -> Result<Option<(usize, &'a arrow_array::Float16Array)>> {
    let Some(column) = batch.column_by_name(name) else {
        return Ok(None);
    };
    let list = column
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .ok_or_else(|| TrainError::shards(path, format!("{name} is not a list column")))?;
    let values = list
        .values()
        .as_any()
        .downcast_ref::<arrow_array::Float16Array>()
        .ok_or_else(|| TrainError::shards(path, format!("{name} is not a float16 list")))?;
    Ok(Some((list.value_length() as usize, values)))
}

/// Which label columns a shard set has; absent ones disable their PWKE decoder heads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelsPresent {
    pub motion: bool,
    pub depth: bool,
    pub semantics: bool,
    /// Label columns whose provenance says they come from random test weights (not labels).
    pub random_test_columns: Vec<String>,
}

/// Reads every episode of the shard directories, in episode-index order per directory.
pub fn load_shard_dirs(
    dirs: &[PathBuf],
    image_size: usize,
) -> Result<(Vec<TrainEpisode>, LabelsPresent)> {
    let mut episodes = Vec::new();
    let mut present = LabelsPresent {
        motion: true,
        depth: true,
        semantics: true,
        random_test_columns: Vec::new(),
    };
    for dir in dirs {
        let manifest = ShardManifest::load(dir).map_err(|e| match e {
            ManifestError::Io { path, source } => TrainError::shards(
                path,
                format!("cannot read the shard manifest ({source}); run `prep run` first"),
            ),
            ManifestError::Format { path, reason } => {
                TrainError::shards(path, format!("not a shard manifest: {reason}"))
            }
        })?;
        if manifest.schema_version != SCHEMA_VERSION {
            return Err(TrainError::shards(
                ShardManifest::path(dir),
                format!(
                    "shards use schema version {}, this trainer reads version {SCHEMA_VERSION}; re-run `prep run` with this version",
                    manifest.schema_version
                ),
            ));
        }
        for entry in &manifest.shards {
            ShardManifest::read_verified(dir, entry).map_err(|problem| match problem {
                ShardProblem::Unreadable { path, reason } => {
                    TrainError::shards(path, format!("missing shard: {reason}"))
                }
                ShardProblem::HashMismatch { path, .. } => TrainError::shards(
                    path,
                    "SHA-256 does not match shards.json (run `prep verify`)",
                ),
            })?;
            let path = dir.join(&entry.file);
            let (mut read, has) = read_shard(&path, image_size)?;
            present.motion &= has.motion;
            present.depth &= has.depth;
            present.semantics &= has.semantics;
            for column in has.random_test_columns {
                if !present.random_test_columns.contains(&column) {
                    present.random_test_columns.push(column);
                }
            }
            episodes.append(&mut read);
        }
    }
    episodes.sort_by_key(|e| e.index);
    Ok((episodes, present))
}

/// The label columns the shard's provenance marks as produced by random test weights.
fn random_test_columns(label_columns: &LabelColumns) -> Vec<String> {
    label_columns
        .iter()
        .filter(|(_, c)| c.provenance.is_random_test_weights())
        .map(|(name, _)| name.clone())
        .collect()
}

fn typed_column<'a, T: 'static>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| {
            TrainError::shards(
                path,
                format!("column '{name}' is missing or has another type"),
            )
        })
}

fn list_values<'a, T: 'static>(
    list: &'a FixedSizeListArray,
    name: &str,
    path: &Path,
) -> Result<&'a T> {
    list.values().as_any().downcast_ref::<T>().ok_or_else(|| {
        TrainError::shards(path, format!("column '{name}' has unexpected element type"))
    })
}

/// Bilinear resize of an RGB u8 image to `size × size`, planar f32 in [0, 1].
fn resize_planar(rgb: &[u8], height: usize, width: usize, size: usize, out: &mut Vec<f32>) {
    let start = out.len();
    out.resize(start + 3 * size * size, 0.0);
    for c in 0..3 {
        for y in 0..size {
            let sy = ((y as f32 + 0.5) * height as f32 / size as f32 - 0.5)
                .clamp(0.0, (height - 1) as f32);
            let (y0, fy) = (sy.floor() as usize, sy - sy.floor());
            let y1 = (y0 + 1).min(height - 1);
            for x in 0..size {
                let sx = ((x as f32 + 0.5) * width as f32 / size as f32 - 0.5)
                    .clamp(0.0, (width - 1) as f32);
                let (x0, fx) = (sx.floor() as usize, sx - sx.floor());
                let x1 = (x0 + 1).min(width - 1);
                let at = |yy: usize, xx: usize| f32::from(rgb[(yy * width + xx) * 3 + c]);
                let v = (1.0 - fy) * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x1))
                    + fy * ((1.0 - fx) * at(y1, x0) + fx * at(y1, x1));
                out[start + (c * size + y) * size + x] = v / 255.0;
            }
        }
    }
}

fn read_shard(path: &Path, image_size: usize) -> Result<(Vec<TrainEpisode>, LabelsPresent)> {
    let file = File::open(path).map_err(|e| TrainError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| TrainError::shards(path, e.to_string()))?;
    // The shard's label-column metadata, parsed once; a shard without label columns has none.
    let label_columns = match builder.schema().metadata().get(metadata::LABEL_COLUMNS) {
        Some(text) => parse_label_columns(text).map_err(|e| {
            TrainError::shards(path, format!("unreadable {}: {e}", metadata::LABEL_COLUMNS))
        })?,
        None => LabelColumns::new(),
    };
    let random_test_columns = random_test_columns(&label_columns);
    let shape_of = |name: &str| -> Vec<usize> {
        label_columns
            .get(name)
            .map(|c| c.shape_per_frame.clone())
            .unwrap_or_default()
    };
    let depth_shape = shape_of(column::DEPTH);
    let semantic_shape = shape_of(column::SEMANTICS);
    let reader = builder
        .build()
        .map_err(|e| TrainError::shards(path, e.to_string()))?;
    let mut episodes: Vec<TrainEpisode> = Vec::new();
    let mut present = LabelsPresent {
        motion: false,
        depth: false,
        semantics: false,
        random_test_columns,
    };
    for batch in reader {
        let batch = batch.map_err(|e| TrainError::shards(path, e.to_string()))?;
        present.motion = batch.column_by_name(column::MOTION_MASK).is_some();
        present.depth = batch.column_by_name(column::DEPTH).is_some();
        present.semantics = batch.column_by_name(column::SEMANTICS).is_some();
        let episode_index = typed_column::<UInt32Array>(&batch, column::EPISODE_INDEX, path)?;
        let keys = typed_column::<StringArray>(&batch, column::EPISODE_KEY, path)?;
        let instructions = typed_column::<StringArray>(&batch, column::INSTRUCTION, path)?;
        let images = typed_column::<BinaryArray>(&batch, &column::image(camera::MAIN), path)?;
        let actions = typed_column::<FixedSizeListArray>(&batch, column::ACTION, path)?;
        let action_values = list_values::<Float32Array>(actions, column::ACTION, path)?;
        let action_dim = actions.value_length() as usize;
        let masks = match batch.column_by_name(column::MOTION_MASK) {
            Some(c) => {
                let list = c
                    .as_any()
                    .downcast_ref::<FixedSizeListArray>()
                    .ok_or_else(|| {
                        TrainError::shards(
                            path,
                            format!("{} is not a list column", column::MOTION_MASK),
                        )
                    })?;
                Some((
                    list,
                    list_values::<UInt8Array>(list, column::MOTION_MASK, path)?,
                ))
            }
            None => None,
        };
        let depth = f16_rows(&batch, column::DEPTH, path)?;
        let semantics = f16_rows(&batch, column::SEMANTICS, path)?;
        if depth.is_some() && depth_shape.len() != 2 {
            return Err(TrainError::shards(
                path,
                "the depth column's shape is not recorded in the metadata",
            ));
        }
        if semantics.is_some() && semantic_shape.is_empty() {
            return Err(TrainError::shards(
                path,
                "the semantics column's shape is not recorded in the metadata",
            ));
        }
        let targets = batch
            .column_by_name(column::MOTION_TARGET_FRAME)
            .and_then(|c| c.as_any().downcast_ref::<UInt32Array>().cloned());
        for row in 0..batch.num_rows() {
            let index = episode_index.value(row);
            if episodes.last().map(|e| e.index) != Some(index) {
                episodes.push(TrainEpisode {
                    index,
                    key: keys.value(row).to_string(),
                    instruction: instructions.value(row).to_string(),
                    frames: 0,
                    images: Vec::new(),
                    image_size,
                    actions: Vec::new(),
                    action_dim,
                    motion_mask: masks.as_ref().map(|_| Vec::new()),
                    mask_cells: masks
                        .as_ref()
                        .map(|(l, _)| (l.value_length() as f64).sqrt() as usize)
                        .unwrap_or(0),
                    motion_gap: None,
                    depth: depth.as_ref().map(|_| Vec::new()),
                    semantics: semantics.as_ref().map(|_| Vec::new()),
                    semantic_dim: semantic_shape.first().copied().unwrap_or(0),
                });
            }
            let Some(episode) = episodes.last_mut() else {
                continue;
            };
            let decoded = image::load_from_memory(images.value(row))
                .map_err(|e| {
                    TrainError::shards(path, format!("episode {index}: bad PNG frame: {e}"))
                })?
                .to_rgb8();
            resize_planar(
                decoded.as_raw(),
                decoded.height() as usize,
                decoded.width() as usize,
                image_size,
                &mut episode.images,
            );
            episode.actions.extend_from_slice(
                &action_values.values()[row * action_dim..(row + 1) * action_dim],
            );
            if let (Some((list, values)), Some(mask)) = (&masks, episode.motion_mask.as_mut()) {
                let n = list.value_length() as usize;
                mask.extend(
                    values.values()[row * n..(row + 1) * n]
                        .iter()
                        .map(|&v| f32::from(v)),
                );
            }
            if let (Some((n, values)), Some(out)) = (&depth, episode.depth.as_mut()) {
                let row_values: Vec<f32> = (row * n..(row + 1) * n)
                    .map(|i| values.value(i).to_f32())
                    .collect();
                out.extend(depth_targets(&row_values, depth_shape[0], depth_shape[1]));
            }
            if let (Some((n, values)), Some(out)) = (&semantics, episode.semantics.as_mut()) {
                let row_values: Vec<f32> = (row * n..(row + 1) * n)
                    .map(|i| values.value(i).to_f32())
                    .collect();
                out.extend(semantic_targets(&row_values, semantic_shape[0]));
            }
            if let (Some(targets), None) = (&targets, episode.motion_gap) {
                let gap = targets.value(row) as usize - episode.frames;
                if gap > 0 {
                    episode.motion_gap = Some(gap);
                }
            }
            episode.frames += 1;
        }
    }
    Ok((episodes, present))
}
