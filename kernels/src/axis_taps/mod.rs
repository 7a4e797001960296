//! A tap table ([`AxisTaps`](deltavla_core::taps::AxisTaps): for each output position, input indices
//! and weights) applied along one axis of a tensor: the separable interpolations of the label models
//! (DINOv2's bicubic position embedding, the DPT head's bilinear upsampling) as a Burn op. On Flex one row-parallel host pass
//! (`host_kernel.rs`); elsewhere, and under Autodiff, the same sum as gathers, products and additions in
//! plain Burn ops (`plain_burn.rs`), which was the Flex path too (five passes over the output per
//! two-tap axis: 12 % of Depth-Anything's forward). Both add the taps' terms in table order, so they
//! agree bit for bit.

mod flex_launch;
mod host_kernel;
mod op;
mod plain_burn;

pub use op::{apply_axis_taps, AxisTapsBackend};
