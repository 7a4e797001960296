//! The label models' dense products on the CPU: linear layers and convolutions, as one Burn op each,
//! with host kernels for ungrouped and depthwise (`depthwise.rs`) convolutions. On Flex they are host kernels over `gemm` (`host_kernel.rs`), split into blocks whose
//! shapes depend only on the problem, never on the thread count, so every block's sums run in the same
//! order at 1 or N threads: a linear layer's rows in blocks of [`LINEAR_ROW_BLOCK`], a convolution's
//! output positions in blocks sized to keep each block's im2col columns in cache. The bias is the
//! block's first write (nothing is zeroed beforehand) and the product is added onto it; what the models
//! do next — a LayerScale factor, the residual, the GELU ([`Then`], [`Epilogue`]) — runs on the block
//! while it is in cache instead of as passes of their own over memory. Flex's own matmul left a second
//! core mostly idle on these shapes, and its convolution spent 3–10× PyTorch's time on the patch
//! embeddings' strided 3×3 kernels (measurements in `docs/decisions.md`). On the cubecl backend and
//! under Autodiff the ops are Burn's matmul, add, multiply, conv2d and GELU (`plain_burn.rs`).

mod depthwise;
mod flex_launch;
mod host_kernel;
mod op;
mod plain_burn;

pub use host_kernel::{ConvGeometry, Epilogue, LINEAR_ROW_BLOCK};
pub use op::{conv2d, depthwise_conv2d_channels_last, linear, DenseBackend, Then};
