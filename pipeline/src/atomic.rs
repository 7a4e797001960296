//! Atomic writes (see `deltavla_core::atomic`) with the pipeline's error, which names the file.

use std::path::Path;

use crate::error::{PipelineError, Result};

pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    deltavla_core::atomic::write_atomic(path, bytes).map_err(|e| PipelineError::io(path, e))
}
