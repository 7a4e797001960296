//! The `prep` job: dataset sources, the staged DAG, label stages, Parquet shards and data cards.

pub mod atomic;
pub mod card;
pub mod cli;
pub mod dag;
pub mod episode;
pub mod error;
pub mod hashing;
pub mod infer;
pub mod inspect;
pub mod orientation;
pub mod plan;
pub mod run;
pub mod sample;
pub mod shards;
pub mod sources;
pub mod stages;
pub mod validate;
