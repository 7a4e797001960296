//! Fused masked attention over token groups: forward (with the per-row log-sum-exp) and backward (dq, dk, dv),
//! as WGSL kernels with a CPU reference. The mask is given as a group per token and a group-permission matrix;
//! score tiles whose group pairs are all forbidden are skipped without being loaded.

mod masked_attention;
mod masked_attention_reference;

pub use masked_attention::{AttentionShape, Gradients, GroupMask, MaskedAttention, TILE};
