//! Vector quantisation for LWVQ: the fused nearest-code kernel (WGSL + CPU reference) and the host-side
//! VQ-VAE pieces around it — losses, straight-through gradients, EMA codebook update with Laplace smoothing,
//! dead-code reset and usage statistics — computed in f64 in a fixed order so they are deterministic.

mod nearest;
mod nearest_reference;
mod training;

pub use nearest::{Nearest, VqNearest};
pub use training::{
    codebook_usage, ema_update, reset_dead_codes, vq_gradients, vq_losses, EmaState, Usage,
    VqGradients, VqLosses,
};
