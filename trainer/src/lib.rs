//! The `train` job: manifests, shard loader, the ΔVLA model and its three training stages.

pub mod checkpoint;
pub mod cli;
pub mod error;
pub mod grad_norm;
pub mod loader;
pub mod manifest;
pub mod model;
pub mod plot;
/// Full reductions that stay exact on lavapipe (shared with the kernels crate's VQ losses).
pub use deltavla_kernels::reduce;
pub mod shards;
pub mod tokenizer;
pub mod train;

/// Rounds to 6 decimals, for logged statistics that should read cleanly.
pub fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}
