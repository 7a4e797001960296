//! PWKE: per encoder (a semantic and a geometry ViT) the sequence [observation patches, region tokens, world
//! tokens]; region tokens may not attend to world tokens (ablation: bidirectional); region tokens use an expert
//! FFN modulated by FiLM from the instruction (ablation: off), the others a second expert. The final region
//! and world tokens are the world knowledge; auxiliary decoders (Eq. 4: a small transformer with one mask
//! token per output cell, training only) reconstruct the prior label maps the shards have (L_cur, MSE); a
//! decoder without labels is disabled.
//!
//! # Shapes
//! - images `[B, 3, S, S]` in [0, 1], tokens `[B, L]` (0 = padding)
//! - `WorldKnowledge`: region `[B, R, D]`, semantic `[B, W, D]`, depth `[B, W, D]`

use burn::module::Param;
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;

use deltavla_models::{DinoV2, PwkeTokens, TimmVit};

use super::block::{AttentionMask, ExpertBlock};
use super::label_decoder::{DecoderShape, LabelDecoder};
use super::pretrained_encoder::{Featurizer, PretrainedEncoder};
use crate::manifest::{AblationConfig, ModelConfig, RegionTokens};

/// A frozen pretrained encoder that replaces the linear patch embedding: its last layer's patch tokens,
/// projected to the model width.
#[derive(Module, Debug)]
pub struct Backbone {
    encoder: DinoV2,
    project: Linear,
}

/// ImageNet mean/std, the normalisation DINOv2 was trained with (images arrive in [0, 1]).
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

impl Backbone {
    pub fn new(encoder: DinoV2, dim: usize, device: &Device) -> Backbone {
        Backbone {
            project: LinearConfig::new(encoder.dim(), dim).init(device),
            encoder: encoder.no_grad(),
        }
    }

    pub fn patch(&self) -> usize {
        self.encoder.patch()
    }

    /// `[B, 3, S, S]` in [0, 1] → `[B, (S/14)², D]`.
    fn forward(&self, images: Tensor<4>) -> Tensor<3> {
        let device = images.device();
        let channel = |v: [f32; 3]| {
            Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 3, 1, 1]), &device)
        };
        let normalised = (images - channel(IMAGENET_MEAN)) / channel(IMAGENET_STD);
        let last = self.encoder.depth() - 1;
        let tokens = self
            .encoder
            .intermediate_layers(normalised, &[last])
            .into_iter()
            .next()
            .map(|layer| layer.patches);
        match tokens {
            Some(t) => self.project.forward(t.detach()),
            None => unreachable!("intermediate_layers returns one entry per tap"),
        }
    }
}

/// One ViT encoder with region and world tokens.
#[derive(Module, Debug)]
pub struct PwkeEncoder {
    patch: Linear,
    backbone: Option<Backbone>,
    position: Param<Tensor<2>>,
    region: Param<Tensor<2>>,
    world: Param<Tensor<2>>,
    blocks: Vec<ExpertBlock>,
    norm: LayerNorm,
    patch_size: usize,
    image_size: usize,
    #[module(skip)]
    mask: AttentionMask,
    region_count: usize,
    world_count: usize,
}

fn parameter(shape: [usize; 2], device: &Device) -> Param<Tensor<2>> {
    Param::from_tensor(Tensor::random(
        shape,
        burn::tensor::Distribution::Normal(0.0, 0.02),
        device,
    ))
}

impl PwkeEncoder {
    pub fn new(
        model: &ModelConfig,
        ablation: &AblationConfig,
        image_size: usize,
        backbone: Option<Backbone>,
        device: &Device,
    ) -> Self {
        let patch_size = backbone.as_ref().map_or(model.patch, Backbone::patch);
        let patches = (image_size / patch_size).pow(2);
        let (r, w) = (model.region_tokens, model.world_tokens);
        // Groups: observation, region, world. Region → world is the one forbidden pair (unless ablated).
        let allowed = (0..9)
            .map(|k| !(ablation.masked_attention && k / 3 == 1 && k % 3 == 2))
            .collect();
        let mask = AttentionMask::new(
            &[patches, r, w],
            allowed,
            model.dim / model.heads,
            model.fused_kernels,
        );
        PwkeEncoder {
            patch: LinearConfig::new(3 * model.patch * model.patch, model.dim).init(device),
            position: parameter([patches, model.dim], device),
            region: parameter([r, model.dim], device),
            world: parameter([w, model.dim], device),
            blocks: (0..model.depth)
                .map(|_| ExpertBlock::new(model.dim, model.heads, 2, device))
                .collect(),
            norm: LayerNormConfig::new(model.dim).init(device),
            backbone,
            patch_size,
            image_size,
            mask,
            region_count: r,
            world_count: w,
        }
    }

    /// Region tokens `[B, R, D]` and world tokens `[B, W, D]`.
    pub fn forward(
        &self,
        images: Tensor<4>,
        film: Option<(Tensor<3>, Tensor<3>)>,
    ) -> (Tensor<3>, Tensor<3>) {
        let [b, _, _, _] = images.dims();
        let (p, n) = (self.patch_size, self.image_size / self.patch_size);
        let device = images.device();
        let dim = self.position.val().dims()[1];
        let embedded = match &self.backbone {
            Some(backbone) => backbone.forward(images),
            None => {
                let patches = images
                    .reshape([b, 3, n, p, n, p])
                    .permute([0, 2, 4, 1, 3, 5])
                    .reshape([b, n * n, 3 * p * p]);
                self.patch.forward(patches)
            }
        };
        let obs = embedded + self.position.val().unsqueeze::<3>();
        let region = self
            .region
            .val()
            .unsqueeze::<3>()
            .expand([b, self.region_count, dim]);
        let world = self
            .world
            .val()
            .unsqueeze::<3>()
            .expand([b, self.world_count, dim]);
        let mut x = Tensor::cat(vec![obs, region, world], 1);
        let s = n * n + self.region_count + self.world_count;
        let mask = self.mask.prepare(&device);
        let selector = |range: std::ops::Range<usize>| {
            let values: Vec<f32> = (0..s)
                .map(|i| if range.contains(&i) { 1.0 } else { 0.0 })
                .collect();
            Tensor::<3>::from_data(TensorData::new(values, [1, s, 1]), &device)
        };
        let region_range = n * n..n * n + self.region_count;
        // FFN-R (FiLM-modulated) serves the observation and region tokens, FFN-W the world tokens (Eq. 3).
        let region_stream = selector(0..region_range.end);
        let world_stream = region_stream.clone().neg().add_scalar(1.0);
        for block in &self.blocks {
            x = block.forward(
                x,
                &mask,
                &[region_stream.clone(), world_stream.clone()],
                film.clone(),
            );
        }
        let x = self.norm.forward(x);
        let region = x.clone().slice_dim(1, region_range);
        let world = x.slice_dim(1, n * n + self.region_count..s);
        (region, world)
    }
}

/// The world knowledge of one observation, per modality.
#[derive(Debug, Clone)]
pub struct WorldKnowledge {
    pub region: Tensor<3>,
    pub semantic: Tensor<3>,
    pub depth: Tensor<3>,
}

/// A PWKE encoder: trained from nothing, or OpenVLA's pretrained featurizer with the tokens inside it.
// Two per model; the size difference between the variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Encoder {
    Scratch(PwkeEncoder),
    Pretrained(PretrainedEncoder),
}

impl Encoder {
    fn forward(
        &self,
        images: Tensor<4>,
        film: Option<(Tensor<3>, Tensor<3>)>,
    ) -> (Tensor<3>, Tensor<3>) {
        match self {
            Encoder::Scratch(e) => e.forward(images, film),
            Encoder::Pretrained(e) => e.forward(images, film),
        }
    }
}

/// Where PWKE's encoders come from.
pub enum EncoderSource {
    /// Trained from nothing; the geometry encoder's patches may come from a frozen DINOv2
    /// (`model.geometry_backbone`).
    Scratch { geometry_backbone: Option<Backbone> },
    /// OpenVLA's pretrained featurizers (LoRA attached).
    Openvla { dino: TimmVit, siglip: TimmVit },
}

#[derive(Module, Debug)]
pub struct Pwke {
    semantic: Encoder,
    geometry: Encoder,
    instruction: Embedding,
    film: Linear,
    motion_decoder: LabelDecoder,
    depth_decoder: LabelDecoder,
    semantic_decoder: LabelDecoder,
    use_film: bool,
    #[module(skip)]
    region_tokens: RegionTokens,
}

/// The label maps the decoders reconstruct: cells per map, and values per cell for the semantic features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LabelMaps {
    /// Motion-mask cells, as the shards have them (the tracker grid: one cell per 8 px).
    pub motion_cells: usize,
    pub depth_cells: usize,
    pub semantic_cells: usize,
    pub semantic_channels: usize,
}

/// Instruction embedding: the mean of the non-padding token embeddings `[B, D]`.
pub fn instruction_embedding(embedding: &Embedding, tokens: Tensor<2, Int>) -> Tensor<2> {
    let [b, l] = tokens.dims();
    let present = tokens.clone().greater_elem(0).float().reshape([b, l, 1]);
    let summed = (embedding.forward(tokens) * present.clone()).sum_dim(1);
    let count = present.sum_dim(1).clamp_min(1.0);
    let [_, _, d] = summed.dims();
    (summed / count).reshape([b, d])
}

impl Pwke {
    // The model's sizes come from the manifest and the shards; a struct for them would only rename these.
    pub fn new(
        model: &ModelConfig,
        ablation: &AblationConfig,
        image_size: usize,
        vocab_rows: usize,
        maps: LabelMaps,
        encoders: EncoderSource,
        device: &Device,
    ) -> Self {
        let decoder = |tokens: usize, cells: usize, channels: usize| {
            LabelDecoder::new(
                DecoderShape::for_model(model, tokens, cells, channels),
                device,
            )
        };
        let (semantic, geometry) = match encoders {
            // The paper's split: semantic cues from SigLIP, depth cues from DINOv2.
            EncoderSource::Openvla { dino, siglip } => {
                let tokens = |seed: u64| PwkeTokens {
                    region: model.region_tokens,
                    world: model.world_tokens,
                    init_std: 0.02,
                    seed,
                    bidirectional: !ablation.masked_attention,
                };
                (
                    Encoder::Pretrained(PretrainedEncoder::new(
                        siglip,
                        Featurizer::Siglip,
                        "semantic",
                        &tokens(1),
                        model.dim,
                        device,
                    )),
                    Encoder::Pretrained(PretrainedEncoder::new(
                        dino,
                        Featurizer::Dino,
                        "geometry",
                        &tokens(2),
                        model.dim,
                        device,
                    )),
                )
            }
            EncoderSource::Scratch { geometry_backbone } => (
                Encoder::Scratch(PwkeEncoder::new(model, ablation, image_size, None, device)),
                Encoder::Scratch(PwkeEncoder::new(
                    model,
                    ablation,
                    image_size,
                    geometry_backbone,
                    device,
                )),
            ),
        };
        Pwke {
            semantic,
            geometry,
            instruction: EmbeddingConfig::new(vocab_rows, model.dim).init(device),
            film: LinearConfig::new(model.dim, 2 * model.dim).init(device),
            motion_decoder: decoder(model.region_tokens, maps.motion_cells, 1),
            depth_decoder: decoder(model.world_tokens, maps.depth_cells, 1),
            semantic_decoder: decoder(
                model.world_tokens,
                maps.semantic_cells,
                maps.semantic_channels,
            ),
            use_film: ablation.film,
            region_tokens: model.region_tokens_from,
        }
    }

    pub fn forward(&self, images: Tensor<4>, tokens: Tensor<2, Int>) -> WorldKnowledge {
        let film = self.use_film.then(|| {
            let e = instruction_embedding(&self.instruction, tokens);
            let [b, d] = e.dims();
            let params = self.film.forward(e).reshape([b, 1, 2 * d]);
            (
                params.clone().slice_dim(2, 0..d),
                params.slice_dim(2, d..2 * d),
            )
        });
        let (geometry_region, depth) = self.geometry.forward(images.clone(), film.clone());
        let (semantic_region, semantic) = self.semantic.forward(images, film);
        let region = match self.region_tokens {
            RegionTokens::Mean => (geometry_region + semantic_region).mul_scalar(0.5),
            RegionTokens::Geometry => geometry_region,
        };
        WorldKnowledge {
            region,
            semantic,
            depth,
        }
    }

    /// The motion mask `[B, cells]` reconstructed from the region tokens (training only).
    pub fn decode_motion(&self, knowledge: &WorldKnowledge) -> Tensor<2> {
        flat(self.motion_decoder.forward(knowledge.region.clone()))
    }

    /// The depth map `[B, cells]` reconstructed from the geometry world tokens (training only).
    pub fn decode_depth(&self, knowledge: &WorldKnowledge) -> Tensor<2> {
        flat(self.depth_decoder.forward(knowledge.depth.clone()))
    }

    /// The SAM feature map `[B, cells · C]` (cell-major) reconstructed from the semantic world tokens
    /// (training only).
    pub fn decode_semantics(&self, knowledge: &WorldKnowledge) -> Tensor<2> {
        flat(self.semantic_decoder.forward(knowledge.semantic.clone()))
    }
}

/// `[B, cells, C]` → `[B, cells · C]`.
fn flat(map: Tensor<3>) -> Tensor<2> {
    let [b, cells, c] = map.dims();
    map.reshape([b, cells * c])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::RegionTokens;

    /// Whether the motion loss reaches the semantic encoder's region tokens.
    fn semantic_region_learns(from: RegionTokens) -> bool {
        let device = Device::flex().autodiff();
        device.seed(1);
        let model = ModelConfig {
            dim: 16,
            depth: 1,
            heads: 2,
            patch: 8,
            region_tokens: 4,
            world_tokens: 2,
            region_tokens_from: from,
            fused_kernels: false,
            ..ModelConfig::default()
        };
        let maps = LabelMaps {
            motion_cells: 4,
            depth_cells: 4,
            semantic_cells: 1,
            semantic_channels: 1,
        };
        let pwke = Pwke::new(
            &model,
            &AblationConfig::default(),
            16,
            64,
            maps,
            EncoderSource::Scratch {
                geometry_backbone: None,
            },
            &device,
        );
        let images =
            Tensor::<4>::random([1, 3, 16, 16], burn::tensor::Distribution::Default, &device);
        let tokens = Tensor::<2, Int>::from_data(TensorData::new(vec![3i64, 5], [1, 2]), &device);
        let knowledge = pwke.forward(images, tokens);
        let grads = pwke
            .decode_motion(&knowledge)
            .powi_scalar(2)
            .mean()
            .backward();
        let Encoder::Scratch(semantic) = &pwke.semantic else {
            unreachable!("built without OpenVLA")
        };
        semantic
            .region
            .val()
            .grad(&grads)
            .and_then(|g| g.abs().sum().try_into_vec_as::<f32>().ok())
            .is_some_and(|v| v[0] > 0.0)
    }

    #[test]
    fn both_encoders_region_tokens_are_supervised_unless_switched_off() {
        assert!(semantic_region_learns(RegionTokens::Mean));
        assert!(!semantic_region_learns(RegionTokens::Geometry));
    }
}
