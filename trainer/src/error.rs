//! Errors of the trainer library.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("{path}: invalid manifest: {reason}")]
    Manifest { path: PathBuf, reason: String },

    #[error("{path}: {reason}")]
    Shards { path: PathBuf, reason: String },

    /// A tensor could not be read back from the device (a failed read-back is never an empty default).
    #[error("device read-back: {0}")]
    Device(String),

    /// The background loader failed or stopped (the reason names the file and episode where it can).
    #[error("data loader: {0}")]
    Loader(String),

    /// A served observation the policy cannot take (`train serve` answers it with an error reply and
    /// keeps serving).
    #[error("bad request: {0}")]
    Request(String),

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl TrainError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainError::Io {
            path: path.into(),
            source,
        }
    }

    pub fn shards(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        TrainError::Shards {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

pub type Result<T, E = TrainError> = std::result::Result<T, E>;
