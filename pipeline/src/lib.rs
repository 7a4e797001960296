//! The `prep` job: dataset sources, the staged DAG, label stages, Parquet shards and data cards.

pub mod cli;
pub mod run;
