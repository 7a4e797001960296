//! Label-model networks in Burn, loaded from the official checkpoints under their own key names.
//!
//! - [`DepthAnythingV2`] (`depth_anything.rs`): Depth-Anything V2, a [`DinoV2`] encoder + the DPT head.
//! - [`SamVit`] (`sam_vit.rs`): SAM's image encoder (ViT-B/L/H and reduced sizes).
//! - [`TinyVit`] (`tiny_vit.rs`): MobileSAM's TinyViT image encoder.
//! - [`Checkpoint`] (`weights.rs`): `.pth` / `.safetensors` reading and strict, fully reported key matching.
//! - [`load_depth_anything`], [`load_sam_encoder`] (`locate.rs`): finding a model in a weights directory.
//! - [`Cotracker3`] (`cotracker3.rs`, with `cotracker_encoder.rs` and `cotracker_update.rs`): CoTracker3's
//!   offline tracker (the model; the predictor, the online mode and the motion stage follow).
//! - [`OpenVla`] (`openvla.rs`, with `timm_vit.rs` and `llama.rs`): OpenVLA-7B's Prismatic DINOv2 + SigLIP
//!   backbone, projector and Llama-2, from the Hugging Face checkpoint ([`HfCheckpoint`],
//!   `hf_checkpoint.rs`: sharded safetensors read one tensor at a time), with LoRA adapters (`lora.rs`).
//! - `layers.rs`, `resample.rs`: the PyTorch-exact building blocks they share.

mod cotracker3;
mod cotracker_encoder;
mod cotracker_locate;
mod cotracker_online;
mod cotracker_predictor;
mod cotracker_sampling;
mod cotracker_update;
mod depth_anything;
mod dinov2;
mod dpt_head;
mod hf_checkpoint;
mod layers;
mod llama;
mod locate;
mod lora;
mod lora_files;
mod openvla;
mod openvla_prompt;
mod pwke_vit;
mod resample;
mod sam_vit;
mod timm_vit;
mod tiny_vit;
mod weights;

pub use cotracker3::{Cotracker3, Cotracker3Config, Encoded, TrackTrace};
pub use cotracker_encoder::{CotrackerEncoder, CotrackerEncoderConfig};
pub use cotracker_locate::{
    load_cotracker3, LocatedTracker, COTRACKER_CONFIG_FILE, COTRACKER_LICENCE,
};
pub use cotracker_online::OnlineSession;
pub use cotracker_predictor::{
    points_on_a_grid, Prediction, PREDICTOR_ITERS, SUPPORT_GRID, VISIBILITY_THRESHOLD,
};
pub use cotracker_update::{UpdateFormer, UpdateFormerConfig};
pub use depth_anything::{DepthAnythingConfig, DepthAnythingV2};
pub use dinov2::{DinoV2, DinoV2Config};
pub use dpt_head::DptHeadConfig;
pub use hf_checkpoint::{HfCheckpoint, INDEX_FILE, SINGLE_FILE};
pub use llama::{Llama, LlamaConfig};
pub use locate::{
    load_depth_anything, load_sam_encoder, LocatedDepthModel, LocatedSamEncoder, SamEncoder,
    CUSTOM_CONFIG_FILE, SAM_CONFIG_FILE,
};
pub use lora::{AdaptedLinear, LoraAdapter, LoraConfig};
pub use lora_files::{
    load_adapters, read_adapter_config, save_adapters, write_merged, MergeReport, ADAPTER_CONFIG,
    ADAPTER_WEIGHTS,
};
pub use openvla::{
    load_openvla_featurizers, load_openvla_language_model, openvla_pixel_values, OpenVla,
    OpenVlaConfig, OpenVlaInputError, OpenVlaTrace, OFFICIAL_CONFIG, REDUCED_CONFIG,
};
pub use openvla_prompt::{openvla_prompt, OpenVlaTokenizer};
pub use pwke_vit::{pwke_layout, PwkeTokens, PwkeVit};
pub use resample::bilinear_align_corners;
pub use sam_vit::{SamVit, SamVitConfig};
pub use timm_vit::{TimmVit, TimmVitConfig, DINOV2_REG4_ID, SIGLIP_SO400M_ID};
pub use tiny_vit::{is_ignored as tiny_vit_key_is_ignored, TinyVit, TinyVitConfig};
pub use weights::{Checkpoint, HostTensor, TensorStore, WeightError, WeightSource};
