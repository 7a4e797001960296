//! Depth-Anything V2 = DINOv2 encoder (`pretrained.*`) + DPT head (`depth_head.*`) → ReLU → relative inverse
//! depth at the input resolution. Loads `depth_anything_v2_vit{s,b,l}.pth` (plain state dicts) and
//! safetensors files with the same keys, unchanged.
//!
//! # Shapes
//! - input `[B, 3, H, W]` (ImageNet-normalised, H and W multiples of 14) → depth `[B, H, W]`

use std::path::Path;

use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::dinov2::{DinoV2, DinoV2Config, LayerTokens};
use crate::dpt_head::{DptHead, DptHeadConfig, DptTrace};
use crate::weights::{Checkpoint, WeightError, WeightSource};

/// A Depth-Anything V2 size: encoder, head and which encoder blocks feed the head.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthAnythingConfig {
    /// `vits`, `vitb`, `vitl`, or a name for a reduced config.
    pub encoder_name: String,
    pub encoder: DinoV2Config,
    pub head: DptHeadConfig,
    pub taps: [usize; 4],
}

impl DepthAnythingConfig {
    fn official(
        name: &str,
        encoder: DinoV2Config,
        features: usize,
        out_channels: [usize; 4],
        taps: [usize; 4],
    ) -> DepthAnythingConfig {
        DepthAnythingConfig {
            encoder_name: name.into(),
            head: DptHeadConfig {
                in_channels: encoder.dim,
                features,
                out_channels,
            },
            encoder,
            taps,
        }
    }

    pub fn vits() -> DepthAnythingConfig {
        Self::official(
            "vits",
            DinoV2Config::vits(),
            64,
            [48, 96, 192, 384],
            [2, 5, 8, 11],
        )
    }

    pub fn vitb() -> DepthAnythingConfig {
        Self::official(
            "vitb",
            DinoV2Config::vitb(),
            128,
            [96, 192, 384, 768],
            [2, 5, 8, 11],
        )
    }

    pub fn vitl() -> DepthAnythingConfig {
        Self::official(
            "vitl",
            DinoV2Config::vitl(),
            256,
            [256, 512, 1024, 1024],
            [4, 11, 17, 23],
        )
    }

    /// The official size whose embedding width matches the checkpoint's position embedding.
    pub fn detect(checkpoint: &Checkpoint) -> Result<DepthAnythingConfig, WeightError> {
        let width = checkpoint
            .shape("pretrained.pos_embed")
            .and_then(|s| s.get(2).copied());
        match width {
            Some(384) => Ok(Self::vits()),
            Some(768) => Ok(Self::vitb()),
            Some(1024) => Ok(Self::vitl()),
            other => Err(WeightError::Unsupported {
                path: checkpoint.path.clone(),
                reason: format!(
                    "not a Depth-Anything V2 ViT-S/B/L checkpoint (pretrained.pos_embed width {other:?}; \
                     expected 384, 768 or 1024)"
                ),
            }),
        }
    }

    /// Licence of the official weights of this size (Small: Apache-2.0; Base/Large: CC-BY-NC 4.0).
    pub fn weights_licence(&self) -> &'static str {
        match self.encoder_name.as_str() {
            "vits" => "Apache-2.0",
            "vitb" | "vitl" => "CC-BY-NC-4.0",
            _ => "unknown (not an official size)",
        }
    }

    /// The official file name of this size's checkpoint.
    pub fn official_file_name(&self) -> String {
        format!("depth_anything_v2_{}.pth", self.encoder_name)
    }
}

/// Everything the parity tests look at.
#[derive(Debug, Clone)]
pub struct DepthTrace {
    pub pos_embed: Tensor<3>,
    pub layers: Vec<LayerTokens>,
    pub head: DptTrace,
    pub depth: Tensor<3>,
}

#[derive(Module, Debug)]
pub struct DepthAnythingV2 {
    pretrained: DinoV2,
    depth_head: DptHead,
    taps: [usize; 4],
    patch: usize,
}

impl DepthAnythingV2 {
    pub fn load(ws: &mut WeightSource, cfg: &DepthAnythingConfig) -> DepthAnythingV2 {
        DepthAnythingV2 {
            pretrained: DinoV2::load(ws, "pretrained", &cfg.encoder),
            depth_head: DptHead::load(ws, "depth_head", &cfg.head, cfg.encoder.patch),
            taps: cfg.taps,
            patch: cfg.encoder.patch,
        }
    }

    /// Loads a checkpoint strictly: every key used, every shape right, nothing left over.
    pub fn from_checkpoint(
        checkpoint: &Checkpoint,
        cfg: &DepthAnythingConfig,
        device: &Device,
    ) -> Result<DepthAnythingV2, WeightError> {
        let mut ws = WeightSource::new(checkpoint, device);
        let model = DepthAnythingV2::load(&mut ws, cfg);
        ws.finish(|_| false)?;
        Ok(model)
    }

    /// Opens `path` (`.pth` or `.safetensors`), detects the official size and loads it.
    pub fn from_file(
        path: &Path,
        device: &Device,
    ) -> Result<(DepthAnythingV2, DepthAnythingConfig, Checkpoint), WeightError> {
        let checkpoint = Checkpoint::open(path)?;
        let cfg = DepthAnythingConfig::detect(&checkpoint)?;
        let model = DepthAnythingV2::from_checkpoint(&checkpoint, &cfg, device)?;
        Ok((model, cfg, checkpoint))
    }

    /// The keys and shapes `cfg` needs, without weights.
    pub fn expected_keys(cfg: &DepthAnythingConfig, device: &Device) -> Vec<(String, Vec<usize>)> {
        let mut ws = WeightSource::probe(device);
        let _ = DepthAnythingV2::load(&mut ws, cfg);
        ws.requested().to_vec()
    }

    pub fn encoder(&self) -> &DinoV2 {
        &self.pretrained
    }

    /// Relative inverse depth `[B, H, W]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        self.trace(x).depth
    }

    /// The forward pass with its intermediate tensors.
    pub fn trace(&self, x: Tensor<4>) -> DepthTrace {
        let [b, _, h, w] = x.dims();
        let (gh, gw) = (h / self.patch, w / self.patch);
        let pos_embed = self.pretrained.interpolated_pos_embed(gh, gw);
        let layers = self.pretrained.intermediate_layers(x, &self.taps);
        let patches: Vec<Tensor<3>> = layers.iter().map(|l| l.patches.clone()).collect();
        let head = self.depth_head.forward(&patches, gh, gw);
        let depth = relu(head.pre_relu.clone()).reshape([b, gh * self.patch, gw * self.patch]);
        DepthTrace {
            pos_embed,
            layers,
            head,
            depth,
        }
    }
}
