//! Label-model networks in Burn, loaded from the official checkpoints under their own key names.
//!
//! - [`depth_anything`]: Depth-Anything V2 ([`dinov2`] encoder + [`dpt_head`]).
//! - [`sam_vit`]: SAM's image encoder (ViT-B/L/H and reduced sizes).
//! - [`tiny_vit`]: MobileSAM's TinyViT image encoder.
//! - [`weights`]: `.pth` / `.safetensors` reading and strict, fully reported key matching.
//! - [`layers`], [`resample`]: the PyTorch-exact building blocks they share.

pub mod depth_anything;
pub mod dinov2;
pub mod dpt_head;
pub mod layers;
pub mod locate;
pub mod resample;
pub mod sam_vit;
pub mod tiny_vit;
pub mod weights;

pub use depth_anything::{DepthAnythingConfig, DepthAnythingV2};
pub use locate::{
    load_depth_anything, load_sam_encoder, LocatedDepthModel, LocatedSamEncoder, SamEncoder,
};
pub use weights::{Checkpoint, WeightError, WeightSource};
