//! Reading a foreign Parquet file's columns (LeRobot's data and metadata files): the whole file or a row
//! range, and typed views of its columns. Every error names the file (and the episode when there is one).

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    LargeBinaryArray, ListArray, RecordBatch, StructArray,
};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::error::{PipelineError, Result};

fn bad(path: &Path, episode: Option<&str>, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, episode, reason)
}

/// Reads a whole Parquet file (all row groups), optionally only some rows.
/// The parquet crate panics on some corrupt files (found by fuzzing, e.g. "Decoder for dict should have
/// been set"): such a panic is this file's bad-input error, not a crash.
fn guard<T>(path: &Path, read: impl FnOnce() -> Result<T>) -> Result<T> {
    deltavla_core::foreign::guarded(read).unwrap_or_else(|panic| {
        Err(bad(
            path,
            None,
            format!("corrupt Parquet data (the Parquet reader failed: {panic})"),
        ))
    })
}

pub(crate) fn read_parquet(path: &Path, rows: Option<(usize, usize)>) -> Result<Vec<RecordBatch>> {
    guard(path, || read_parquet_unguarded(path, rows))
}

fn read_parquet_unguarded(path: &Path, rows: Option<(usize, usize)>) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| PipelineError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| bad(path, None, format!("not a readable Parquet file: {e}")))?;
    let reader = builder
        .with_batch_size(4096)
        .build()
        .map_err(|e| bad(path, None, e.to_string()))?;
    let mut batches = Vec::new();
    let mut seen = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| bad(path, None, format!("corrupt Parquet data: {e}")))?;
        let n = batch.num_rows();
        match rows {
            None => batches.push(batch),
            Some((from, to)) => {
                let start = from.max(seen);
                let end = to.min(seen + n);
                if start < end {
                    batches.push(batch.slice(start - seen, end - start));
                }
            }
        }
        seen += n;
    }
    Ok(batches)
}

pub(crate) fn column(
    batch: &RecordBatch,
    name: &str,
    path: &Path,
    episode: Option<&str>,
) -> Result<ArrayRef> {
    batch.column_by_name(name).cloned().ok_or_else(|| {
        bad(
            path,
            episode,
            format!("column '{name}' declared in info.json is missing"),
        )
    })
}

pub(crate) fn binary_values(
    array: &ArrayRef,
    path: &Path,
    episode: &str,
    name: &str,
) -> Result<Vec<Vec<u8>>> {
    let bytes = match array.data_type() {
        DataType::Struct(_) => {
            let s = array
                .as_any()
                .downcast_ref::<StructArray>()
                .ok_or_else(|| bad(path, Some(episode), format!("{name}: bad struct")))?;
            s.column_by_name("bytes").cloned().ok_or_else(|| {
                bad(
                    path,
                    Some(episode),
                    format!("{name}: image struct has no 'bytes' field"),
                )
            })?
        }
        _ => array.clone(),
    };
    let rows = bytes.len();
    let get = |row: usize| -> Result<Vec<u8>> {
        if bytes.is_null(row) {
            return Err(bad(
                path,
                Some(episode),
                format!("{name}: frame {row} has no image bytes"),
            ));
        }
        if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
            Ok(b.value(row).to_vec())
        } else if let Some(b) = bytes.as_any().downcast_ref::<LargeBinaryArray>() {
            Ok(b.value(row).to_vec())
        } else {
            Err(bad(
                path,
                Some(episode),
                format!("{name}: image bytes have type {:?}", bytes.data_type()),
            ))
        }
    };
    (0..rows).map(get).collect()
}

/// A vector column (fixed-size or variable list of f32/f64) as rows of f32.
pub(crate) fn vector_values(
    array: &ArrayRef,
    path: &Path,
    episode: &str,
    name: &str,
) -> Result<(Vec<f32>, usize)> {
    let (values, offsets): (ArrayRef, Vec<usize>) =
        if let Some(list) = array.as_any().downcast_ref::<FixedSizeListArray>() {
            let dim = list.value_length() as usize;
            (
                list.values().clone(),
                (0..=list.len()).map(|i| i * dim).collect(),
            )
        } else if let Some(list) = array.as_any().downcast_ref::<ListArray>() {
            (
                list.values().clone(),
                list.value_offsets().iter().map(|&o| o as usize).collect(),
            )
        } else {
            return Err(bad(
                path,
                Some(episode),
                format!(
                    "{name}: expected a list column, found {:?}",
                    array.data_type()
                ),
            ));
        };
    let flat: Vec<f32> = if let Some(v) = values.as_any().downcast_ref::<Float32Array>() {
        v.values().to_vec()
    } else if let Some(v) = values.as_any().downcast_ref::<Float64Array>() {
        v.values().iter().map(|&x| x as f32).collect()
    } else {
        return Err(bad(
            path,
            Some(episode),
            format!(
                "{name}: expected float values, found {:?}",
                values.data_type()
            ),
        ));
    };
    let rows = offsets.len() - 1;
    let dim = if rows == 0 {
        0
    } else {
        offsets[1] - offsets[0]
    };
    let mut out = Vec::with_capacity(rows * dim);
    for row in 0..rows {
        let (a, b) = (offsets[row], offsets[row + 1]);
        if b - a != dim {
            return Err(bad(
                path,
                Some(episode),
                format!("{name}: row {row} has {} values, row 0 has {dim}", b - a),
            ));
        }
        out.extend_from_slice(&flat[a..b]);
    }
    Ok((out, dim))
}

pub(crate) fn int_values(
    array: &ArrayRef,
    path: &Path,
    episode: &str,
    name: &str,
) -> Result<Vec<i64>> {
    array
        .as_any()
        .downcast_ref::<Int64Array>()
        .map(|a| a.values().to_vec())
        .ok_or_else(|| {
            bad(
                path,
                Some(episode),
                format!("{name}: expected int64, found {:?}", array.data_type()),
            )
        })
}

pub(crate) fn arrow_select_concat(batches: &[RecordBatch], path: &Path) -> Result<RecordBatch> {
    match batches {
        [] => Err(bad(path, None, "the Parquet file has no rows")),
        [one] => Ok(one.clone()),
        many => arrow_select::concat::concat_batches(&many[0].schema(), many)
            .map_err(|e| bad(path, None, e.to_string())),
    }
}

pub(crate) fn walk_parquet(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| PipelineError::io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| PipelineError::io(dir, e))?;
        let path = entry.path();
        if path.is_dir() {
            out.extend(walk_parquet(&path)?);
        } else if path.extension().is_some_and(|e| e == "parquet") {
            out.push(path);
        }
    }
    Ok(out)
}

/// A float column (float32 or float64) as f64: timestamps and the like.
pub(crate) fn float_values(
    array: &ArrayRef,
    path: &Path,
    episode: &str,
    name: &str,
) -> Result<Vec<f64>> {
    if let Some(a) = array.as_any().downcast_ref::<Float64Array>() {
        return Ok(a.values().to_vec());
    }
    if let Some(a) = array.as_any().downcast_ref::<Float32Array>() {
        return Ok(a.values().iter().map(|&v| f64::from(v)).collect());
    }
    Err(bad(
        path,
        Some(episode),
        format!(
            "{name}: expected float32 or float64, found {:?}",
            array.data_type()
        ),
    ))
}

/// One column of a Parquet file, read alone (the other columns are not decoded).
pub(crate) fn read_one_column(path: &Path, name: &str) -> Result<Vec<RecordBatch>> {
    guard(path, || read_one_column_unguarded(path, name))
}

fn read_one_column_unguarded(path: &Path, name: &str) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| PipelineError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| bad(path, None, format!("not a readable Parquet file: {e}")))?;
    let leaves: Vec<usize> = builder
        .parquet_schema()
        .columns()
        .iter()
        .enumerate()
        .filter(|(_, c)| c.path().parts().first().map(String::as_str) == Some(name))
        .map(|(i, _)| i)
        .collect();
    if leaves.is_empty() {
        return Err(bad(path, None, format!("column '{name}' is missing")));
    }
    let mask = parquet::arrow::ProjectionMask::leaves(builder.parquet_schema(), leaves);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(4096)
        .build()
        .map_err(|e| bad(path, None, e.to_string()))?;
    reader
        .map(|b| b.map_err(|e| bad(path, None, format!("corrupt Parquet data: {e}"))))
        .collect()
}

/// Rows `first .. first + count` of a Parquet file with every column, decoding only the row groups that
/// hold them.
pub(crate) fn read_row_range(path: &Path, first: usize, count: usize) -> Result<RecordBatch> {
    guard(path, || read_row_range_unguarded(path, first, count))
}

fn read_row_range_unguarded(path: &Path, first: usize, count: usize) -> Result<RecordBatch> {
    let file = File::open(path).map_err(|e| PipelineError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| bad(path, None, format!("not a readable Parquet file: {e}")))?;
    let (mut groups, mut group_start, mut skipped) = (Vec::new(), 0usize, None);
    for (g, meta) in builder.metadata().row_groups().iter().enumerate() {
        let rows = usize::try_from(meta.num_rows()).unwrap_or(0);
        if group_start + rows > first && group_start < first + count {
            skipped.get_or_insert(group_start);
            groups.push(g);
        }
        group_start += rows;
    }
    let offset = first - skipped.unwrap_or(first);
    let reader = builder
        .with_row_groups(groups)
        .with_batch_size(4096)
        .build()
        .map_err(|e| bad(path, None, e.to_string()))?;
    let batches: Vec<RecordBatch> = reader
        .map(|b| b.map_err(|e| bad(path, None, format!("corrupt Parquet data: {e}"))))
        .collect::<Result<_>>()?;
    let batch = arrow_select_concat(&batches, path)?;
    if offset + count > batch.num_rows() {
        return Err(bad(
            path,
            None,
            format!("rows {first}..{} are past the file's end", first + count),
        ));
    }
    Ok(batch.slice(offset, count))
}
