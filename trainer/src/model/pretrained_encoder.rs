//! A PWKE encoder on one of OpenVLA's pretrained featurizers (`model.backbone = "openvla"`): the region and
//! world tokens live inside the pretrained ViT (`deltavla_models::PwkeVit`: the Eq. 2 mask, FFN-R = the
//! pretrained MLP under FiLM, FFN-W a trainable copy of it), whose linear layers carry LoRA adapters. Around
//! it: the featurizer's own input normalisation, a FiLM adapter from the model's instruction FiLM
//! (`[γ | β]` of width `dim`) to the featurizer's width — zero-initialised, so training starts from the
//! pretrained features — and a projection of the final tokens to `dim`, so the label decoders, LWVQ and
//! the policy see the same widths as with the from-scratch encoders.
//!
//! # Shapes
//! - images `[B, 3, S, S]` in [0, 1] (S = the checkpoint's image size); FiLM `(γ, β)` `[B, 1, dim]` each
//! - output `(region [B, R, dim], world [B, W, dim])`

use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;
use deltavla_models::{PwkeTokens, PwkeVit, TimmVit};

/// Which featurizer: it decides the input normalisation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Featurizer {
    /// DINOv2: ImageNet's mean and std.
    Dino,
    /// SigLIP: mean 0.5, std 0.5.
    Siglip,
}

#[derive(Module, Debug)]
pub struct PretrainedEncoder {
    vit: PwkeVit,
    film: Linear,
    project: Linear,
    #[module(skip)]
    mean: [f32; 3],
    #[module(skip)]
    std: [f32; 3],
}

impl PretrainedEncoder {
    pub fn new(
        vit: TimmVit,
        kind: Featurizer,
        name: &str,
        tokens: &PwkeTokens,
        dim: usize,
        device: &Device,
    ) -> PretrainedEncoder {
        let width = vit.dim();
        let (mean, std) = match kind {
            Featurizer::Dino => ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]),
            Featurizer::Siglip => ([0.5; 3], [0.5; 3]),
        };
        PretrainedEncoder {
            vit: PwkeVit::attach(vit, name, tokens),
            film: LinearConfig::new(2 * dim, 2 * width)
                .with_initializer(Initializer::Zeros)
                .init(device),
            project: LinearConfig::new(width, dim).init(device),
            mean,
            std,
        }
    }

    pub fn forward(
        &self,
        images: Tensor<4>,
        film: Option<(Tensor<3>, Tensor<3>)>,
    ) -> (Tensor<3>, Tensor<3>) {
        let device = images.device();
        let channel = |v: [f32; 3]| {
            Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 3, 1, 1]), &device)
        };
        let normalised = (images - channel(self.mean)) / channel(self.std);
        let film = film.map(|(gamma, beta)| {
            let mapped = self.film.forward(Tensor::cat(vec![gamma, beta], 2));
            let w = mapped.dims()[2] / 2;
            (
                mapped.clone().slice_dim(2, 0..w),
                mapped.slice_dim(2, w..2 * w),
            )
        });
        let (region, world) = self.vit.forward(normalised, film);
        (self.project.forward(region), self.project.forward(world))
    }
}
