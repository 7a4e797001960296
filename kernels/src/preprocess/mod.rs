//! The image preprocessing of the three label models, each a WGSL launcher plus a CPU reference.

pub mod cotracker;
mod cotracker_reference;
pub mod depth_anything;
mod depth_anything_reference;
pub mod sam;
mod sam_reference;

pub use cotracker::{CotrackerPreprocess, ValueRange};
pub use depth_anything::DepthAnythingPreprocess;
pub use sam::{SamPreprocess, SamPreprocessed};
