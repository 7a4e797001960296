//! CoTracker3's feature encoder (`fnet`, the reference's `BasicEncoder` with instance norm): a 7×7 stride-2
//! convolution, four stages of two residual blocks (the last three stages halve the resolution), every stage's
//! output resized to `1/stride` of the input with bilinear align_corners=True, concatenated, and a 3×3 + 1×1
//! convolution head. The tracker L2-normalises the result per pixel and builds its correlation pyramid on it.
//!
//! Instance norms carry no weights (PyTorch's `InstanceNorm2d` default: no affine, no running statistics,
//! eps 1e-5), so the checkpoint holds convolutions only; the stage widths, which the reference hard-codes,
//! are read from their shapes.
//!
//! # Shapes
//! - input `[B, 3, H, W]`, values `2 · (v / 255) − 1` → features `[B, output_dim, H / stride, W / stride]`

use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::layers::{Conv2d, ConvShape};
use crate::resample::bilinear_align_corners;
use crate::weights::{key, Checkpoint, WeightError, WeightSource};

/// `InstanceNorm2d`'s epsilon.
const INSTANCE_NORM_EPS: f64 = 1e-5;

/// The encoder's sizes.
#[derive(Debug, Clone, PartialEq)]
pub struct CotrackerEncoderConfig {
    pub input_dim: usize,
    /// Output channels of the stem and of the four stages (the official model: 64, 96, 128, 128).
    pub widths: [usize; 4],
    /// The feature width (the tracker's `latent_dim`; 128 officially).
    pub output_dim: usize,
    /// Output resolution relative to the input (4 officially).
    pub stride: usize,
}

impl CotrackerEncoderConfig {
    /// The official CoTracker3 encoder.
    pub fn official() -> CotrackerEncoderConfig {
        CotrackerEncoderConfig {
            input_dim: 3,
            widths: [64, 96, 128, 128],
            output_dim: 128,
            stride: 4,
        }
    }

    /// The sizes of the encoder stored under `prefix` (`fnet` in CoTracker checkpoints), read from the shapes
    /// of its convolutions; `stride` is not recorded in a checkpoint.
    pub fn detect(
        checkpoint: &Checkpoint,
        prefix: &str,
        stride: usize,
    ) -> Result<CotrackerEncoderConfig, WeightError> {
        let dim = |name: &str, axis: usize| -> Result<usize, WeightError> {
            let k = key(prefix, name);
            checkpoint
                .shape(&k)
                .and_then(|s| s.get(axis).copied())
                .ok_or_else(|| WeightError::Unsupported {
                    path: checkpoint.path.clone(),
                    reason: format!("not a CoTracker checkpoint: no 4-d tensor {k}"),
                })
        };
        let stage = |i: usize| dim(&format!("layer{i}.0.conv1.weight"), 0);
        Ok(CotrackerEncoderConfig {
            input_dim: dim("conv1.weight", 1)?,
            widths: [stage(1)?, stage(2)?, stage(3)?, stage(4)?],
            output_dim: dim("conv3.weight", 0)?,
            stride,
        })
    }
}

/// PyTorch's `InstanceNorm2d` without affine: each channel of each sample normalised over H × W (biased
/// variance).
fn instance_norm(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let flat = x.reshape([b, c, h * w]);
    let mean = flat.clone().mean_dim(2);
    let centred = flat - mean;
    let var = centred.clone().powi_scalar(2).mean_dim(2);
    (centred / (var + INSTANCE_NORM_EPS).sqrt()).reshape([b, c, h, w])
}

/// Two 3×3 convolutions with instance norm and ReLU, plus a 1×1 projection of the input when the block
/// changes resolution.
#[derive(Module, Debug)]
struct ResidualBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    downsample: Option<Conv2d>,
}

impl ResidualBlock {
    fn load(
        ws: &mut WeightSource,
        prefix: &str,
        inputs: usize,
        outputs: usize,
        stride: usize,
    ) -> Self {
        ResidualBlock {
            conv1: Conv2d::load(
                ws,
                &key(prefix, "conv1"),
                ConvShape::same(inputs, outputs, 3).stride(stride),
            ),
            conv2: Conv2d::load(
                ws,
                &key(prefix, "conv2"),
                ConvShape::same(outputs, outputs, 3),
            ),
            downsample: (stride != 1).then(|| {
                Conv2d::load(
                    ws,
                    &key(prefix, "downsample.0"),
                    ConvShape::same(inputs, outputs, 1).stride(stride),
                )
            }),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(instance_norm(self.conv1.forward(x.clone())));
        let y = relu(instance_norm(self.conv2.forward(y)));
        let x = match &self.downsample {
            Some(conv) => instance_norm(conv.forward(x)),
            None => x,
        };
        relu(x + y)
    }
}

#[derive(Module, Debug)]
pub struct CotrackerEncoder {
    conv1: Conv2d,
    /// Four stages of two blocks each.
    stages: Vec<Vec<ResidualBlock>>,
    conv2: Conv2d,
    conv3: Conv2d,
    stride: usize,
}

impl CotrackerEncoder {
    /// Builds the encoder from the tensors under `prefix`.
    pub fn load(ws: &mut WeightSource, prefix: &str, cfg: &CotrackerEncoderConfig) -> Self {
        let w = cfg.widths;
        let conv1 = Conv2d::load(
            ws,
            &key(prefix, "conv1"),
            ConvShape::same(cfg.input_dim, w[0], 7).stride(2),
        );
        let mut inputs = w[0];
        let mut stages = Vec::with_capacity(4);
        for (i, &width) in w.iter().enumerate() {
            let stride = if i == 0 { 1 } else { 2 };
            let layer = key(prefix, &format!("layer{}", i + 1));
            stages.push(vec![
                ResidualBlock::load(ws, &key(&layer, "0"), inputs, width, stride),
                ResidualBlock::load(ws, &key(&layer, "1"), width, width, 1),
            ]);
            inputs = width;
        }
        let concatenated: usize = w.iter().sum();
        CotrackerEncoder {
            conv1,
            stages,
            conv2: Conv2d::load(
                ws,
                &key(prefix, "conv2"),
                ConvShape::same(concatenated, 2 * cfg.output_dim, 3),
            ),
            conv3: Conv2d::load(
                ws,
                &key(prefix, "conv3"),
                ConvShape::same(2 * cfg.output_dim, cfg.output_dim, 1),
            ),
            stride: cfg.stride,
        }
    }

    /// `[B, C, H, W]` with values in [−1, 1] → `[B, output_dim, H / stride, W / stride]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        let (out_h, out_w) = (h / self.stride, w / self.stride);
        let mut x = relu(instance_norm(self.conv1.forward(x)));
        let mut scales = Vec::with_capacity(self.stages.len());
        for stage in &self.stages {
            for block in stage {
                x = block.forward(x);
            }
            scales.push(bilinear_align_corners(x.clone(), out_h, out_w));
        }
        let x = relu(instance_norm(self.conv2.forward(Tensor::cat(scales, 1))));
        self.conv3.forward(x)
    }
}
