//! Vector quantisation for LWVQ: the fused nearest-code kernel (a Burn op: WGSL on wgpu, plain Burn on Flex;
//! plus an f64 CPU reference) and the host-side
//! VQ-VAE pieces around it — losses, straight-through gradients, EMA codebook update with Laplace smoothing,
//! dead-code reset and usage statistics — computed in f64 in a fixed order so they are deterministic.

mod cube_launch;
mod nearest;
mod nearest_op;
mod nearest_reference;
mod plain_burn;
mod straight_through;
mod training;

pub use nearest::{Nearest, VqNearest};
pub use nearest_op::{nearest_codes, nearest_codes_grouped, NearestCodes, VqBackend};
pub use straight_through::{vector_quantize, vector_quantize_grouped, VectorQuantized};
pub use training::{
    codebook_usage, ema_update, reset_dead_codes, vq_gradients, vq_losses, EmaState, Usage,
    VqGradients, VqLosses,
};
