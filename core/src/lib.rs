//! What `prep` and `train` share, with no GPU dependencies: the shard schema and manifest, content hashing,
//! atomic writes, f16 conversions, resampling tap tables, and the provenance of label columns.
//!
//! The pipeline writes shards through [`schema`] and [`manifest`]; the trainer reads them through the same
//! items, so the format is defined once.

pub mod atomic;
pub mod f16;
pub mod foreign;
pub mod hashing;
pub mod host_memory;
pub mod logging;
pub mod manifest;
pub mod orientation;
pub mod output;
pub mod provenance;
pub mod schema;
pub mod taps;

pub use manifest::{ManifestError, ShardEntry, ShardManifest, ShardProblem};
pub use provenance::{Provenance, WeightsOrigin, RANDOM_TEST_WEIGHTS};
pub use schema::{Element, LabelColumn, LabelColumns, SCHEMA_VERSION};

/// Rounds to 6 decimals, for statistics that should read cleanly in cards and logs.
pub fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}
