//! Point tracking kernels. `lucas_kanade` is the weight-free pyramidal Lucas–Kanade grid tracker: the motion
//! stage's fallback when no CoTracker3 weights are given (the CoTracker3 port is `models`' and the
//! `cotracker` stage's).

mod lucas_kanade;
mod lucas_kanade_reference;

pub use lucas_kanade::{LucasKanade, Tracks, MAX_ITERATIONS, MAX_LEVELS, MAX_RADIUS};
