//! What `prep run` is asked to do, and what it reports back.

use std::path::PathBuf;

use crate::stages::motion::{MotionParams, TrackerChoice};
use crate::stages::semantics::SemanticsParams;

/// What to do with an episode whose data is bad.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OnError {
    /// Stop at the first bad episode, naming its file and episode (the default).
    Fail,
    /// Quarantine bad episodes (listed in the data card) and go on.
    Skip,
}

/// Where the kernels run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EngineChoice {
    /// WGSL kernels on the wgpu device chosen by --device.
    Wgpu,
    /// Plain-Rust CPU references: slow, but bit-identical on every machine.
    Cpu,
}

/// Which Burn backend the label models run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelBackend {
    /// Burn's wgpu backend when the engine's adapter is a real GPU, else Burn's CPU backend (a software
    /// adapter such as lavapipe is far slower than the CPU backend).
    Auto,
    /// Burn's CPU backend (Flex) on every core; bytes do not depend on the thread count.
    Flex,
    /// Burn's wgpu backend on the adapter `--device` chose (needs `--engine wgpu`), software adapters included.
    Wgpu,
}

#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Dataset to read; `None`: the embedded synthetic sample, written under `out`.
    pub source: Option<PathBuf>,
    /// The object-store URL `source` is a local mirror of (`--source s3://…`): the card names the URL,
    /// so the card does not depend on where a worker kept its copy.
    pub source_url: Option<String>,
    /// The source's format (a name in `sources::FORMATS`); `None`: recognised from the path.
    pub format: Option<String>,
    /// `--role`, `--instruction`, `--fps`, `--rotate-180`: how the source's streams become an episode.
    pub roles: crate::sources::RoleChoices,
    /// The dataset family the card names (`--dataset`).
    pub dataset: String,
    /// Directory holding label-model weights under their official file names.
    pub weights: Option<PathBuf>,
    pub out: PathBuf,
    /// Episodes processed in parallel (output bytes do not depend on it).
    pub jobs: usize,
    pub engine: EngineChoice,
    pub model_backend: ModelBackend,
    pub device: deltavla_kernels::DeviceOptions,
    pub on_error: OnError,
    pub episodes_per_shard: usize,
    pub motion: MotionParams,
    pub tracker: TrackerChoice,
    pub semantics: SemanticsParams,
    /// Frames per forward pass of the depth model.
    pub depth_batch: usize,
    /// Draw progress bars on stderr (when it is a terminal).
    pub progress: bool,
}

/// What a run did, for the command's summary and for tests.
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    pub episodes: usize,
    pub frames: usize,
    pub shards_written: usize,
    pub shards_unchanged: usize,
    pub stage_runs_computed: usize,
    pub stage_runs_cached: usize,
    pub quarantined: usize,
}

/// Options for a run of the embedded sample into `out` on the CPU references, for the pipeline's tests.
#[cfg(test)]
pub(crate) fn sample_options(out: &std::path::Path, motion: MotionParams) -> RunOptions {
    RunOptions {
        source: None,
        source_url: None,
        format: None,
        roles: Default::default(),
        dataset: "libero".into(),
        weights: None,
        out: out.to_path_buf(),
        jobs: 2,
        engine: EngineChoice::Cpu,
        model_backend: ModelBackend::Auto,
        device: Default::default(),
        on_error: OnError::Fail,
        episodes_per_shard: 20,
        motion,
        tracker: TrackerChoice::Lk,
        semantics: Default::default(),
        depth_batch: crate::stages::depth::DEFAULT_DEPTH_BATCH,
        progress: false,
    }
}
