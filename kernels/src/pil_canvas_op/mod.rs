//! SAM's model input as a Burn op: Pillow's 8-bit two-pass resize, `(x − mean) / std`, zero padding to a
//! square canvas (what `preprocess::SamPreprocess` computes on our own wgpu harness), so that on Burn's wgpu
//! backend the encoder's input is computed on the encoder's device and never read back: the WGSL kernel on
//! the cubecl backend (`cube_launch.rs`), the same integer arithmetic on the host for Flex (`host.rs`). The
//! preprocessing's CPU reference (`preprocess/sam_reference.rs`) and Pillow's own output (the fixtures) are
//! the independent checks.

mod cube_launch;
mod host;
mod op;

pub use op::{pil_canvas_tensor, PilCanvas, PilCanvasBackend};
