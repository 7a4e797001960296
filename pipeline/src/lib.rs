//! The `prep` job: dataset sources, the staged DAG, label stages, Parquet shards and data cards.
//!
//! The contract, re-exported here: a [`Source`] lists and loads [`Episode`]s; a [`Stage`] turns an episode
//! (and the outputs of the stages it reads) into label columns; [`run`] drives the whole job from
//! [`RunOptions`]. Everything else is internal; ARCHITECTURE.md at the repository root is the map.

mod atomic;
mod card;
pub mod cli;
pub mod cluster;
mod dag;
mod episode;
mod error;
mod infer;
mod infer_track;
mod inspect;
/// Shared with `train serve`, which turns simulator frames the way raw LIBERO HDF5 frames are turned here.
use deltavla_core::orientation;
mod plan;
mod run;
mod sample;
mod shards;
mod sources;
mod stages;
pub mod storage;
mod validate;

pub use card::{CARD_JSON, CARD_MARKDOWN, THROUGHPUT_HEADING, THROUGHPUT_KEY};
pub use dag::{
    ColumnSpec, Element, Producer, Stage, StageContext, StageInput, StageOutput, Upstream,
};
pub use deltavla_models::COTRACKER_CONFIG_FILE;
pub use episode::{CameraFrames, Episode, MAIN_CAMERA, WRIST_CAMERA};
pub use error::{PipelineError, Result};
pub use run::{run, EngineChoice, ModelBackend, OnError, RunOptions, RunReport};
pub use sample::{write_embedded_sample, SampleSpec};
pub use shards::{ShardInput, ShardLayout};
pub use sources::roles::parse_choice as parse_role_choice;
pub use sources::video::{
    decoder_name as video_decoder_name, VideoDecoders, DEFAULT_TOLERANCE_S as VIDEO_TOLERANCE_S,
};
pub use sources::{
    open as open_source, open_as as open_source_as, EpisodeRef, Format, Locator, Opened, Role,
    RoleChoices, Roles, Source, VideoSpan, FORMATS,
};
pub use stages::cotracker::CotrackerTracker;
pub use stages::depth::{DepthStage, CUSTOM_CONFIG_FILE};
pub use stages::motion::{MotionEnd, MotionParams, MotionStage, PointTracker, TrackerChoice};
pub use stages::semantics::{Precision, SemanticsParams, SemanticsStage, SAM_CONFIG_FILE};
