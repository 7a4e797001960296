//! Byte-level decoders of the foreign formats `prep` reads that deltavla implements itself, and the fuzz
//! targets of every reader of user files. The decoders do no I/O of their own (the TFRecord reader takes
//! any `Read + Seek`) and depend on nothing; on any input they return an error, never panic, and never
//! allocate more than the input could hold. [`fuzz_targets`] drives them and the crates prep uses for the
//! other formats (MCAP, PNG/JPEG, Parquet, `.pth`, LeRobot's metadata JSON) under libFuzzer (`fuzz/`) and in CI
//! (`tests/fuzz_corpus.rs`).

pub mod foxglove;
pub mod fuzz_targets;
pub mod lerobot_meta;
pub mod mcap_records;
pub mod pixels;
pub mod protobuf_wire;
pub mod ros2_cdr;
pub mod tf_example;
pub mod tfrecord;
