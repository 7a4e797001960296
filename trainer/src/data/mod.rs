//! Training data from `prep`'s shards, with memory bounded by a shuffle window rather than the dataset:
//! [`index`] reads where every episode is (small columns only), [`split`] holds out episodes stratified by
//! task, [`episode`] reads one episode's row group (frames as u8 at the model's size, the phase's columns
//! only), and [`stream`] shuffles windows of episodes into batches on background threads, resumable from a
//! checkpoint's position.

pub mod episode;
pub mod index;
pub mod split;
pub mod stream;

pub use episode::{
    frame_size, read_episode, FrameResize, FrameSize, LoadedEpisode, Wanted, DEPTH_GRID,
};
pub use index::{ColumnLayout, DatasetIndex, DepthRange, EpisodeEntry, LabelsPresent};
pub use split::{record_split, stratified_split, Split};
pub use stream::{
    permutation, Batch, EpisodeLoader, LoaderPosition, Prefetcher, SampleRef, SampleStream,
    StreamShape,
};
