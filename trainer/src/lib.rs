//! The `train` job: manifests, shard loader, the ΔVLA model and its three training stages.
//!
//! The contract, re-exported here: a [`Manifest`] describes an experiment; [`DatasetIndex`] indexes `prep`'s
//! shards through the shared schema (`deltavla_core::schema`); [`train()`] runs the stages; [`Policy`]
//! loads a trained run and acts on an [`Observation`] (what `train serve` serves, [`serve`]); [`cli`] is the
//! `train` command. Everything else is internal.

mod checkpoint;
pub mod cli;
mod closed_loop;
mod context;
pub mod data;
mod error;
mod evaluate;
mod grad_norm;
mod host;
mod manifest;
mod model;
mod phase;
mod plot;
pub mod run_record;
pub mod serve;
/// Full reductions that stay exact on lavapipe (shared with the kernels crate's VQ losses).
use deltavla_kernels::reduce;
pub mod tokenizer;
mod train;
mod trainable_record;

pub use data::{DatasetIndex, LabelsPresent, LoaderPosition};
pub use error::{Result, TrainError};
pub use manifest::{Backend, EvalConfig, Manifest};
pub use serve::{ActionChunk, CheckpointChoice, Frame, FrameOrientation, Observation, Policy};
pub use train::{train, TrainReport};
