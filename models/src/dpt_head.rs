//! Depth-Anything V2's DPT head (no BatchNorm, no class-token readout): four 1×1 projections of the tapped
//! ViT layers, resized to 4×, 2×, 1× and ½× the patch grid, 3×3 "rn" convs to `features` channels, four
//! fusion blocks (two residual conv units each, bilinear align_corners=True upsampling, 1×1 out conv), then
//! `output_conv1` → bilinear to 14× the patch grid → `output_conv2` (3×3, ReLU, 1×1, ReLU).
//! Keys follow the checkpoint, including its index gaps (`resize_layers.2` is an identity,
//! `output_conv2.1`/`.3` are ReLUs).
//!
//! # Shapes
//! - input: four `[B, N, C_vit]` token maps of a `grid_h`×`grid_w` patch grid
//! - output: `[B, 1, 14·grid_h, 14·grid_w]` before the final ReLU

use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::layers::{Conv2d, ConvShape, ConvTranspose2d};
use crate::resample::bilinear_align_corners;
use crate::weights::{key, WeightSource};

/// Channels of the head.
#[derive(Debug, Clone, PartialEq)]
pub struct DptHeadConfig {
    /// The ViT's embedding size.
    pub in_channels: usize,
    pub features: usize,
    pub out_channels: [usize; 4],
}

/// Second-to-last conv width; fixed in Depth-Anything V2.
const HEAD_FEATURES_2: usize = 32;

#[derive(Module, Debug)]
struct ResidualConvUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualConvUnit {
    fn load(ws: &mut WeightSource, prefix: &str, features: usize) -> ResidualConvUnit {
        let shape = ConvShape::same(features, features, 3);
        ResidualConvUnit {
            conv1: Conv2d::load(ws, &key(prefix, "conv1"), shape),
            conv2: Conv2d::load(ws, &key(prefix, "conv2"), shape),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let out = self.conv1.forward(relu(x.clone()));
        let out = self.conv2.forward(relu(out));
        out + x
    }
}

#[derive(Module, Debug)]
struct FusionBlock {
    res_conf_unit1: ResidualConvUnit,
    res_conf_unit2: ResidualConvUnit,
    out_conv: Conv2d,
}

impl FusionBlock {
    fn load(ws: &mut WeightSource, prefix: &str, features: usize) -> FusionBlock {
        FusionBlock {
            res_conf_unit1: ResidualConvUnit::load(ws, &key(prefix, "resConfUnit1"), features),
            res_conf_unit2: ResidualConvUnit::load(ws, &key(prefix, "resConfUnit2"), features),
            out_conv: Conv2d::load(
                ws,
                &key(prefix, "out_conv"),
                ConvShape::same(features, features, 1),
            ),
        }
    }

    /// `path` from the coarser level, `skip` from this level (absent for the coarsest), upsampled to `size`
    /// (or 2× when `None`).
    fn forward(
        &self,
        path: Tensor<4>,
        skip: Option<Tensor<4>>,
        size: Option<[usize; 2]>,
    ) -> Tensor<4> {
        let mut out = path;
        if let Some(skip) = skip {
            out = out + self.res_conf_unit1.forward(skip);
        }
        let out = self.res_conf_unit2.forward(out);
        let [_, _, h, w] = out.dims();
        let [th, tw] = size.unwrap_or([2 * h, 2 * w]);
        self.out_conv.forward(bilinear_align_corners(out, th, tw))
    }
}

/// Intermediate tensors the parity tests compare.
#[derive(Debug, Clone)]
pub struct DptTrace {
    pub refinenet4: Tensor<4>,
    pub output_conv1: Tensor<4>,
    pub pre_relu: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct DptHead {
    projects: Vec<Conv2d>,
    resize_up4: ConvTranspose2d,
    resize_up2: ConvTranspose2d,
    resize_down2: Conv2d,
    layer_rn: Vec<Conv2d>,
    refinenets: Vec<FusionBlock>,
    output_conv1: Conv2d,
    output_conv2_a: Conv2d,
    output_conv2_b: Conv2d,
    patch: usize,
}

impl DptHead {
    /// Builds the head from the tensors under `prefix` (`depth_head` in Depth-Anything checkpoints).
    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &DptHeadConfig, patch: usize) -> DptHead {
        let oc = cfg.out_channels;
        let f = cfg.features;
        let projects = (0..4)
            .map(|i| {
                Conv2d::load(
                    ws,
                    &key(prefix, &format!("projects.{i}")),
                    ConvShape::same(cfg.in_channels, oc[i], 1),
                )
            })
            .collect();
        let resize_up4 = ConvTranspose2d::load(ws, &key(prefix, "resize_layers.0"), oc[0], 4);
        let resize_up2 = ConvTranspose2d::load(ws, &key(prefix, "resize_layers.1"), oc[1], 2);
        let resize_down2 = Conv2d::load(
            ws,
            &key(prefix, "resize_layers.3"),
            ConvShape::same(oc[3], oc[3], 3).stride(2),
        );
        let layer_rn = (0..4)
            .map(|i| {
                Conv2d::load(
                    ws,
                    &key(prefix, &format!("scratch.layer{}_rn", i + 1)),
                    ConvShape::same(oc[i], f, 3).no_bias(),
                )
            })
            .collect();
        let refinenets = (0..4)
            .map(|i| FusionBlock::load(ws, &key(prefix, &format!("scratch.refinenet{}", i + 1)), f))
            .collect();
        DptHead {
            projects,
            resize_up4,
            resize_up2,
            resize_down2,
            layer_rn,
            refinenets,
            output_conv1: Conv2d::load(
                ws,
                &key(prefix, "scratch.output_conv1"),
                ConvShape::same(f, f / 2, 3),
            ),
            output_conv2_a: Conv2d::load(
                ws,
                &key(prefix, "scratch.output_conv2.0"),
                ConvShape::same(f / 2, HEAD_FEATURES_2, 3),
            ),
            output_conv2_b: Conv2d::load(
                ws,
                &key(prefix, "scratch.output_conv2.2"),
                ConvShape::same(HEAD_FEATURES_2, 1, 1),
            ),
            patch,
        }
    }

    /// The head on four tapped token maps; returns the output before the final ReLU and the traced tensors.
    pub fn forward(&self, layers: &[Tensor<3>], grid_h: usize, grid_w: usize) -> DptTrace {
        let maps: Vec<Tensor<4>> = layers
            .iter()
            .zip(&self.projects)
            .enumerate()
            .map(|(i, (tokens, project))| {
                let [b, _, c] = tokens.dims();
                let grid = tokens
                    .clone()
                    .swap_dims(1, 2)
                    .reshape([b, c, grid_h, grid_w]);
                let x = project.forward(grid);
                match i {
                    0 => self.resize_up4.forward(x),
                    1 => self.resize_up2.forward(x),
                    2 => x,
                    _ => self.resize_down2.forward(x),
                }
            })
            .collect();
        let rn: Vec<Tensor<4>> = maps
            .into_iter()
            .zip(&self.layer_rn)
            .map(|(x, conv)| conv.forward(x))
            .collect();
        let size = |t: &Tensor<4>| {
            let [_, _, h, w] = t.dims();
            [h, w]
        };
        let path4 = self.refinenets[3].forward(rn[3].clone(), None, Some(size(&rn[2])));
        let path3 =
            self.refinenets[2].forward(path4.clone(), Some(rn[2].clone()), Some(size(&rn[1])));
        let path2 = self.refinenets[1].forward(path3, Some(rn[1].clone()), Some(size(&rn[0])));
        let path1 = self.refinenets[0].forward(path2, Some(rn[0].clone()), None);
        let output_conv1 = self.output_conv1.forward(path1);
        let up = bilinear_align_corners(
            output_conv1.clone(),
            grid_h * self.patch,
            grid_w * self.patch,
        );
        let pre_relu = self
            .output_conv2_b
            .forward(relu(self.output_conv2_a.forward(up)));
        DptTrace {
            refinenet4: path4,
            output_conv1,
            pre_relu,
        }
    }
}
