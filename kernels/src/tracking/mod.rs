//! Point tracking kernels. `lucas_kanade` is the weight-free pyramidal Lucas–Kanade grid tracker the motion
//! stage uses until CoTracker3 is ported.

mod lucas_kanade;
mod lucas_kanade_reference;

pub use lucas_kanade::{LucasKanade, Tracks};
