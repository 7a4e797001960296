//! The shard set's index: where every episode lives (file, row group), its length and instruction, and the
//! label layout every shard must share. It reads only the small columns (episode index, key,
//! instruction), after checking each shard against its manifest entry, so opening a
//! LIBERO suite costs megabytes, not the frames.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Array, RecordBatch, StringArray, UInt32Array};
use arrow_schema::{DataType, Schema};
use deltavla_core::schema::{camera, column, metadata, parse_label_columns, LabelColumns};
use deltavla_core::{ManifestError, ShardManifest, ShardProblem, SCHEMA_VERSION};
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::arrow::ProjectionMask;

use crate::error::{Result, TrainError};

/// One episode of the shard set: where to read it and what the trainer needs to know before it does.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeEntry {
    pub index: u32,
    pub key: String,
    pub instruction: String,
    pub frames: usize,
    /// Index into [`DatasetIndex::files`].
    pub file: usize,
    /// The episode's row group (`prep` writes one per episode).
    pub row_group: usize,
}

/// Which label columns a shard set has; absent ones disable their PWKE decoder heads.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LabelsPresent {
    pub motion: bool,
    pub depth: bool,
    pub semantics: bool,
    /// Label columns whose provenance says they come from random test weights (not labels).
    pub random_test_columns: Vec<String>,
}

/// Per-frame sizes of the columns the trainer reads; every shard of a set must agree on them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColumnLayout {
    pub action_dim: usize,
    /// Width of `observation.state` (0 when the shards have none).
    pub state_dim: usize,
    /// Side of the motion mask grid (0 without motion labels).
    pub mask_cells: usize,
    /// `[H, W]` of the depth column.
    pub depth_shape: Option<[usize; 2]>,
    /// Shape of the semantics column per frame (`[C, G, G]`).
    pub semantic_shape: Option<Vec<usize>>,
}

/// The depth column's smallest and largest value over the whole shard set, from the Parquet footers'
/// statistics (no value is read): the depth targets are normalised per dataset with it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRange {
    pub min: f32,
    pub max: f32,
}

/// Every episode of the shard directories, in episode-index order (stable across directories).
#[derive(Clone)]
pub struct DatasetIndex {
    pub files: Vec<PathBuf>,
    /// Each file's parsed footer, in `files` order.
    pub(crate) readers: Vec<ArrowReaderMetadata>,
    pub episodes: Vec<EpisodeEntry>,
    pub labels: LabelsPresent,
    pub layout: ColumnLayout,
    /// Set when the shards have depth labels.
    pub depth_range: Option<DepthRange>,
}

impl DatasetIndex {
    /// Checks every shard directory's manifest (schema version, each file's SHA-256) and indexes its
    /// episodes.
    pub fn open(dirs: &[PathBuf]) -> Result<DatasetIndex> {
        let mut files = Vec::new();
        let mut readers = Vec::new();
        let mut episodes = Vec::new();
        let mut labels: Option<LabelsPresent> = None;
        let mut layout: Option<ColumnLayout> = None;
        let mut depth_range: Option<DepthRange> = None;
        for dir in dirs {
            for entry in &verified_manifest(dir)?.shards {
                let path = dir.join(&entry.file);
                let shard = index_shard(&path, files.len())?;
                match &layout {
                    None => layout = Some(shard.layout.clone()),
                    Some(first) if *first != shard.layout => {
                        return Err(TrainError::shards(
                            &path,
                            format!(
                                "its columns do not match the first shard's ({:?} vs {first:?}); \
                                 train on shards made by one `prep run` configuration",
                                shard.layout
                            ),
                        ))
                    }
                    Some(_) => {}
                }
                let present = labels.get_or_insert_with(|| shard.labels.clone());
                present.motion &= shard.labels.motion;
                present.depth &= shard.labels.depth;
                present.semantics &= shard.labels.semantics;
                for name in shard.labels.random_test_columns {
                    if !present.random_test_columns.contains(&name) {
                        present.random_test_columns.push(name);
                    }
                }
                if shard.labels.depth {
                    let range = footer_depth_range(&shard.reader, &path)?;
                    depth_range = Some(match depth_range {
                        None => range,
                        Some(r) => DepthRange {
                            min: r.min.min(range.min),
                            max: r.max.max(range.max),
                        },
                    });
                }
                files.push(path);
                readers.push(shard.reader);
                episodes.extend(shard.episodes);
            }
        }
        let (Some(labels), Some(layout)) = (labels, layout) else {
            let first = dirs.first().cloned().unwrap_or_default();
            return Err(TrainError::shards(
                first,
                "the shard directories hold no shards",
            ));
        };
        episodes.sort_by_key(|e| e.index);
        Ok(DatasetIndex {
            files,
            readers,
            episodes,
            depth_range: labels.depth.then_some(depth_range).flatten(),
            labels,
            layout,
        })
    }
}

/// The depth column's range over every row group of one shard, from the footer's statistics.
fn footer_depth_range(reader: &ArrowReaderMetadata, path: &Path) -> Result<DepthRange> {
    let missing = || {
        TrainError::shards(
            path,
            "the depth column has no min/max statistics in the Parquet footer; re-write the shards with `prep run`",
        )
    };
    let leaf = reader
        .parquet_schema()
        .columns()
        .iter()
        .position(|c| c.path().parts().first().map(String::as_str) == Some(column::DEPTH))
        .ok_or_else(missing)?;
    let half = |bytes: Option<&[u8]>| -> Result<f32> {
        let bytes: [u8; 2] = bytes.and_then(|b| b.try_into().ok()).ok_or_else(missing)?;
        Ok(half::f16::from_le_bytes(bytes).to_f32())
    };
    let mut range = DepthRange {
        min: f32::INFINITY,
        max: f32::NEG_INFINITY,
    };
    for group in reader.metadata().row_groups() {
        let stats = group.column(leaf).statistics().ok_or_else(missing)?;
        range.min = range.min.min(half(stats.min_bytes_opt())?);
        range.max = range.max.max(half(stats.max_bytes_opt())?);
    }
    if !(range.min.is_finite() && range.max.is_finite()) {
        return Err(missing());
    }
    Ok(range)
}

/// The manifest of `dir`, after its schema version and every shard's SHA-256 are checked.
fn verified_manifest(dir: &Path) -> Result<ShardManifest> {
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
        ShardManifest::check(dir, entry).map_err(|problem| match problem {
            ShardProblem::Unreadable { path, reason } => {
                TrainError::shards(path, format!("missing shard: {reason}"))
            }
            ShardProblem::HashMismatch { path, .. } => TrainError::shards(
                path,
                "SHA-256 does not match shards.json (run `prep verify`)",
            ),
        })?;
    }
    Ok(manifest)
}

struct ShardIndex {
    reader: ArrowReaderMetadata,
    episodes: Vec<EpisodeEntry>,
    labels: LabelsPresent,
    layout: ColumnLayout,
}

/// The per-frame length of a fixed-size list column, if the schema has it.
fn list_length(schema: &Schema, name: &str, path: &Path) -> Result<Option<usize>> {
    match schema.field_with_name(name) {
        Err(_) => Ok(None),
        Ok(field) => match field.data_type() {
            DataType::FixedSizeList(_, n) => Ok(Some(*n as usize)),
            other => Err(TrainError::shards(
                path,
                format!("column '{name}' is {other}, not a fixed-size list"),
            )),
        },
    }
}

/// The label-column record of a shard's metadata (none for a shard without label columns).
pub(crate) fn label_columns_of(schema: &Schema, path: &Path) -> Result<LabelColumns> {
    match schema.metadata().get(metadata::LABEL_COLUMNS) {
        Some(text) => parse_label_columns(text).map_err(|e| {
            TrainError::shards(path, format!("unreadable {}: {e}", metadata::LABEL_COLUMNS))
        }),
        None => Ok(LabelColumns::new()),
    }
}

/// The file's Parquet footer, parsed once and shared by every read of its row groups.
pub(crate) fn open_metadata(path: &Path) -> Result<ArrowReaderMetadata> {
    let file = File::open(path).map_err(|e| TrainError::io(path, e))?;
    ArrowReaderMetadata::load(&file, ArrowReaderOptions::default())
        .map_err(|e| TrainError::shards(path, e.to_string()))
}

fn index_shard(path: &Path, file: usize) -> Result<ShardIndex> {
    let reader = open_metadata(path)?;
    let schema = reader.schema().clone();
    let label_columns = label_columns_of(&schema, path)?;
    if schema.index_of(&column::image(camera::MAIN)).is_err() {
        return Err(TrainError::shards(
            path,
            format!("no '{}' column", column::image(camera::MAIN)),
        ));
    }
    let shape_of = |name: &str| label_columns.get(name).map(|c| c.shape_per_frame.clone());
    let has = |name: &str| schema.index_of(name).is_ok();
    let depth_shape = match (has(column::DEPTH), shape_of(column::DEPTH)) {
        (false, _) => None,
        (true, Some(shape)) if shape.len() == 2 => Some([shape[0], shape[1]]),
        (true, _) => {
            return Err(TrainError::shards(
                path,
                "the depth column's [H, W] shape is not recorded in the metadata",
            ))
        }
    };
    let semantic_shape = match (has(column::SEMANTICS), shape_of(column::SEMANTICS)) {
        (false, _) => None,
        (true, Some(shape)) if !shape.is_empty() => Some(shape),
        (true, _) => {
            return Err(TrainError::shards(
                path,
                "the semantics column's shape is not recorded in the metadata",
            ))
        }
    };
    let action_dim = list_length(&schema, column::ACTION, path)?
        .ok_or_else(|| TrainError::shards(path, format!("no '{}' column", column::ACTION)))?;
    let state_dim = list_length(&schema, column::STATE, path)?.unwrap_or(0);
    let mask_cells = list_length(&schema, column::MOTION_MASK, path)?
        .map(|n| (n as f64).sqrt().round() as usize)
        .unwrap_or(0);
    let labels = LabelsPresent {
        motion: has(column::MOTION_MASK),
        depth: depth_shape.is_some(),
        semantics: semantic_shape.is_some(),
        random_test_columns: label_columns
            .iter()
            .filter(|(_, c)| c.provenance.is_random_test_weights())
            .map(|(name, _)| name.clone())
            .collect(),
    };
    let groups = reader.metadata().num_row_groups();
    let mut episodes: Vec<EpisodeEntry> = Vec::with_capacity(groups);
    for group in 0..groups {
        let mut episode: Option<EpisodeEntry> = None;
        for batch in read_row_group(
            &reader,
            path,
            group,
            &[
                column::EPISODE_INDEX,
                column::EPISODE_KEY,
                column::INSTRUCTION,
            ],
        )? {
            let index = typed::<UInt32Array>(&batch, column::EPISODE_INDEX, path)?;
            let keys = typed::<StringArray>(&batch, column::EPISODE_KEY, path)?;
            let instructions = typed::<StringArray>(&batch, column::INSTRUCTION, path)?;
            for row in 0..batch.num_rows() {
                let entry = episode.get_or_insert_with(|| EpisodeEntry {
                    index: index.value(row),
                    key: keys.value(row).to_string(),
                    instruction: instructions.value(row).to_string(),
                    frames: 0,
                    file,
                    row_group: group,
                });
                if entry.index != index.value(row) {
                    return Err(TrainError::shards(
                        path,
                        format!(
                            "row group {group} holds episodes {} and {}; `prep` writes one row group per episode",
                            entry.index,
                            index.value(row)
                        ),
                    ));
                }
                entry.frames += 1;
            }
        }
        if let Some(entry) = episode {
            if episodes.iter().any(|e| e.index == entry.index) {
                return Err(TrainError::shards(
                    path,
                    format!(
                        "episode {} spans several row groups; `prep` writes one row group per episode",
                        entry.index
                    ),
                ));
            }
            episodes.push(entry);
        }
    }
    Ok(ShardIndex {
        reader,
        episodes,
        labels,
        layout: ColumnLayout {
            action_dim,
            state_dim,
            mask_cells,
            depth_shape,
            semantic_shape,
        },
    })
}

/// The named columns (those the file has) of one row group, as record batches.
pub(crate) fn read_row_group(
    reader: &ArrowReaderMetadata,
    path: &Path,
    group: usize,
    names: &[&str],
) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| TrainError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, reader.clone());
    let schema = builder.schema();
    let roots: Vec<usize> = names
        .iter()
        .filter_map(|n| schema.index_of(n).ok())
        .collect();
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    builder
        .with_projection(mask)
        .with_row_groups(vec![group])
        .build()
        .map_err(|e| TrainError::shards(path, e.to_string()))?
        .map(|batch| batch.map_err(|e| TrainError::shards(path, e.to_string())))
        .collect()
}

pub(crate) fn typed<'a, T: 'static>(
    batch: &'a RecordBatch,
    name: &str,
    path: &Path,
) -> Result<&'a T> {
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
