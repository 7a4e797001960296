//! The `train` job: manifests, shard loader, the ΔVLA model and its three training stages.

pub mod cli;
