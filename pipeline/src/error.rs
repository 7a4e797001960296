//! Errors of the pipeline library. Each names the file and, where there is one, the episode.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum PipelineError {
    /// Bad or unreadable input data.
    #[error("{path}{}: {reason}", episode.as_ref().map(|e| format!(" (episode {e})")).unwrap_or_default())]
    Input {
        path: PathBuf,
        episode: Option<String>,
        reason: String,
    },

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// An object-store request that failed, or an object that is not what it should be.
    #[error("{url}: {reason}")]
    Storage { url: String, reason: String },

    #[error(transparent)]
    Kernel(#[from] deltavla_kernels::KernelError),

    #[error("{0}")]
    Other(String),
}

impl PipelineError {
    pub fn input(
        path: impl Into<PathBuf>,
        episode: Option<&str>,
        reason: impl Into<String>,
    ) -> Self {
        PipelineError::Input {
            path: path.into(),
            episode: episode.map(str::to_string),
            reason: reason.into(),
        }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        PipelineError::Io {
            path: path.into(),
            source,
        }
    }

    /// Whether `--on-error skip` may quarantine the episode this error is about and go on.
    pub fn is_episode_input_error(&self) -> bool {
        matches!(
            self,
            PipelineError::Input {
                episode: Some(_),
                ..
            }
        )
    }
}

impl From<deltavla_core::ManifestError> for PipelineError {
    fn from(error: deltavla_core::ManifestError) -> Self {
        match error {
            deltavla_core::ManifestError::Io { path, source } => PipelineError::Io { path, source },
            deltavla_core::ManifestError::Format { path, reason } => PipelineError::Input {
                path,
                episode: None,
                reason: format!("not a shard manifest: {reason}"),
            },
        }
    }
}

pub type Result<T, E = PipelineError> = std::result::Result<T, E>;
