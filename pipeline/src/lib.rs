//! The `prep` job: dataset sources, the staged DAG, label stages, Parquet shards and data cards.

pub mod atomic;
pub mod cli;
pub mod episode;
pub mod error;
pub mod hashing;
pub mod orientation;
pub mod run;
pub mod sample;
pub mod sources;
pub mod validate;
