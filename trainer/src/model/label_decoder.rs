//! Eq. 4's auxiliary decoder f_Dec: a small transformer over [knowledge tokens, one learnable mask token
//! per output cell] that reconstructs a label map from the mask tokens' outputs (training only). Every
//! token sees every other; each mask token has its own embedding, so it knows which cell it stands for.
//!
//! # Shapes
//! - input `[B, T, D]` (region or world tokens), output `[B, cells, channels]`

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;

use super::block::{AttentionMask, ExpertBlock};

#[derive(Module, Debug)]
pub struct LabelDecoder {
    mask_tokens: Param<Tensor<2>>,
    blocks: Vec<ExpertBlock>,
    norm: LayerNorm,
    head: Linear,
    #[module(skip)]
    mask: AttentionMask,
    cells: usize,
}

/// How one decoder is shaped.
#[derive(Debug, Clone, Copy)]
pub struct DecoderShape {
    /// Knowledge tokens it reads.
    pub tokens: usize,
    /// Output cells (one mask token each) and values per cell.
    pub cells: usize,
    pub channels: usize,
    pub dim: usize,
    pub heads: usize,
    pub layers: usize,
    pub fused_kernels: bool,
}

impl DecoderShape {
    /// A decoder of `tokens` knowledge tokens into `cells` × `channels`, at the model's width, heads and
    /// `model.decoder_layers`.
    pub fn for_model(
        model: &crate::manifest::ModelConfig,
        tokens: usize,
        cells: usize,
        channels: usize,
    ) -> DecoderShape {
        DecoderShape {
            tokens,
            cells,
            channels,
            dim: model.dim,
            heads: model.heads,
            layers: model.decoder_layers,
            fused_kernels: model.fused_kernels,
        }
    }
}

impl LabelDecoder {
    pub fn new(shape: DecoderShape, device: &Device) -> Self {
        let cells = shape.cells.max(1);
        let mask = AttentionMask::new(
            &[shape.tokens, cells],
            vec![true; 4],
            shape.dim / shape.heads.max(1),
            shape.fused_kernels,
        );
        LabelDecoder {
            mask_tokens: Param::from_tensor(Tensor::random(
                [cells, shape.dim],
                burn::tensor::Distribution::Normal(0.0, 0.02),
                device,
            )),
            blocks: (0..shape.layers.max(1))
                .map(|_| ExpertBlock::new(shape.dim, shape.heads, 1, device))
                .collect(),
            norm: LayerNormConfig::new(shape.dim).init(device),
            head: LinearConfig::new(shape.dim, shape.channels.max(1)).init(device),
            mask,
            cells,
        }
    }

    /// `[B, T, D]` knowledge tokens → `[B, cells, channels]`.
    pub fn forward(&self, knowledge: Tensor<3>) -> Tensor<3> {
        let [b, t, d] = knowledge.dims();
        let device = knowledge.device();
        let queries = self
            .mask_tokens
            .val()
            .unsqueeze::<3>()
            .expand([b, self.cells, d]);
        let mut x = Tensor::cat(vec![knowledge, queries], 1);
        let mask = self.mask.prepare(&device);
        let everyone = Tensor::<3>::ones([1, t + self.cells, 1], &device);
        for block in &self.blocks {
            x = block.forward(x, &mask, std::slice::from_ref(&everyone), None);
        }
        self.head
            .forward(self.norm.forward(x.slice_dim(1, t..t + self.cells)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_mask_token_reconstructs_its_own_cell() {
        let device = Device::flex();
        device.seed(5);
        let decoder = LabelDecoder::new(
            DecoderShape {
                tokens: 3,
                cells: 6,
                channels: 2,
                dim: 8,
                heads: 2,
                layers: 1,
                fused_kernels: false,
            },
            &device,
        );
        let knowledge =
            Tensor::<3>::random([2, 3, 8], burn::tensor::Distribution::Default, &device);
        let out = decoder.forward(knowledge);
        assert_eq!(out.dims(), [2, 6, 2]);
        // A map, not one value broadcast: the cells of one sample differ.
        let values = out.try_into_vec_as::<f32>().unwrap();
        let first_cell = &values[0..2];
        assert!(
            (1..6).any(|c| values[2 * c..2 * c + 2] != *first_cell),
            "{values:?}"
        );
    }
}
