//! The embedded sample: a small synthetic LIBERO-like dataset generated on the fly, written in both on-disk
//! layouts the readers support (LeRobot v2 Parquet and original LIBERO HDF5), so each run exercises both.

pub mod scene;
mod writer;

pub use writer::{write_embedded_sample, SampleSpec};
