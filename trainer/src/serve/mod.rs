//! Serving a trained run: [`Policy`] (load a run's checkpoints, `act` on one observation) and the
//! websocket server that speaks openpi's policy protocol to simulator clients (`eval/libero_eval.py`,
//! or openpi's own LIBERO example with `--frames upright`).

mod policy;
pub mod protocol;
pub mod server;

pub use policy::{
    ActionChunk, CheckpointChoice, Frame, FrameOrientation, Observation, Policy, MAX_FRAME_SIDE,
};
