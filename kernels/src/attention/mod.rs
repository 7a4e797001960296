//! Fused masked attention over token groups: forward (with the per-row log-sum-exp) and backward (dq, dk, dv).
//! The mask is a group per token and a group-permission matrix; score tiles whose group pairs are all
//! forbidden are skipped without being loaded. As a Burn op ([`fused_masked_attention`]): WGSL kernels on
//! the cubecl wgpu backend, plain Burn ops on Flex, a hand-written backward under Autodiff; plus an f64 CPU
//! reference ([`MaskedAttention`]) the parity tests hold both against.

mod autodiff;
mod blocking;
mod cube_launch;
mod fused_op;
mod group_mask;
mod masked_attention_reference;
mod plain_burn;

pub use blocking::TileBlocking;
pub use fused_op::{
    fused_masked_attention, fused_masked_attention_backward, fused_masked_attention_forward,
    AttentionLayout, FusedAttentionBackend, DEFAULT_TILES_PER_DISPATCH,
};
pub use group_mask::{AttentionShape, Gradients, GroupMask, MAX_DIM, TILE};
pub use masked_attention_reference::MaskedAttention;
