//! The ΔVLA model in Burn, one module per file: shared transformer blocks with group-masked attention,
//! PWKE (prior-guided world knowledge extraction), LWVQ (latent world variation quantisation) and the policy
//! with CV-Atten. Sizes come from the manifest's `[model]` section.

pub mod block;
pub mod label_decoder;
pub mod lm_core;
pub mod lwvq;
pub mod policy;
pub mod pretrained_encoder;
pub mod pwke;
