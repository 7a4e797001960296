//! The `train` job: manifests, shard loader, the ΔVLA model and its three training stages.

pub mod checkpoint;
pub mod cli;
pub mod error;
pub mod grad_norm;
pub mod loader;
pub mod manifest;
pub mod model;
pub mod plot;
pub mod reduce;
pub mod shards;
pub mod tokenizer;
pub mod train;

/// Rounds to 6 decimals, for logged statistics that should read cleanly.
pub fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}
