//! TFRecord files (the container of RLDS / TFDS datasets), read without TensorFlow: the framing and its
//! two checksums are `deltavla_formats::tfrecord`'s; here they are read from files, with errors naming the
//! file and the record, so a flipped bit or a cut file is never a silently different episode.

use std::fs::File;
use std::path::Path;

use deltavla_formats::tfrecord::{self as framing, RecordError};

use crate::error::{PipelineError, Result};

fn open(path: &Path) -> Result<(File, u64)> {
    let file = File::open(path).map_err(|e| PipelineError::io(path, e))?;
    let size = file
        .metadata()
        .map_err(|e| PipelineError::io(path, e))?
        .len();
    Ok((file, size))
}

/// Where each record starts (byte offset of its header), in file order; a defective record is listed
/// last, so reading it reports the defect for that record (and `--on-error skip` can quarantine it).
pub fn index(path: &Path) -> Result<Vec<u64>> {
    let (mut file, size) = open(path)?;
    framing::index(&mut file, size).map_err(|e| PipelineError::io(path, e))
}

/// The data of record number `record`, whose header is at `offset` (from `index`), both checksums verified.
pub fn read(path: &Path, offset: u64, record: usize) -> Result<Vec<u8>> {
    let (mut file, size) = open(path)?;
    framing::read(&mut file, size, offset).map_err(|e| match e {
        RecordError::Io(e) => PipelineError::io(path, e),
        defect => PipelineError::input(
            path,
            None,
            format!("record {record} (byte {offset}): {defect}"),
        ),
    })
}
