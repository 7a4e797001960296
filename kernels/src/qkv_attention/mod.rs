//! Unmasked multi-head self-attention straight from a fused q/k/v projection (DINOv2's and timm's
//! layout, or TinyViT's with its per-head offset biases), as a Burn op. On Flex a host kernel (`host_kernel.rs`) runs each head's queries in blocks
//! over gemm, reading q, k and v in place and writing each head's columns of the output: the split into
//! heads, the transposes and the concatenation of query blocks that Burn's tensors needed were 13 % of
//! a Depth-Anything V2 frame, against 2 % for PyTorch's strided batched matmul. On the cubecl backend
//! and under Autodiff it is the heads split out and Burn's attention op (`op.rs`).

mod flex_launch;
mod host_kernel;
mod op;

pub use host_kernel::{QkvShape, QUERY_BLOCK};
pub use op::{qkv_attention, qkv_self_attention, QkvAttentionBackend, QkvLayout};
