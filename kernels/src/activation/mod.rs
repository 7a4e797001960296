//! Softmax and the exact GELU for the label models' inference on the CPU: Flex's own run libm's scalar
//! `expf` / `erff` per element, which was 16 % of Depth-Anything V2's forward pass. Here they are
//! branch-free approximations the compiler vectorises (`vector_math.rs`: exp within 2 ulp, erf within
//! 5e-7), in row- and chunk-parallel host kernels (`host_kernel.rs`, same bytes at any thread count). As a
//! Burn op (`activation_op.rs`): the host kernels on Flex (`flex_launch.rs`), Burn's own ops on the cubecl
//! backend and under Autodiff.

mod activation_op;
mod flex_launch;
mod host_kernel;
mod vector_math;

pub use activation_op::{gelu, softmax_last, ActivationBackend};
pub(crate) use host_kernel::{gelu_in_place, scaled_softmax_rows_in_place};
