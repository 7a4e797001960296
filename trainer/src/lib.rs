//! The `train` job: manifests, shard loader, the ΔVLA model and its three training stages.

pub mod cli;
pub mod error;
pub mod loader;
pub mod manifest;
pub mod shards;
pub mod tokenizer;
