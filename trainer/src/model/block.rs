//! A pre-norm transformer block whose attention follows a token-group mask and whose feed-forward network
//! can be chosen per token (expert FFNs) and modulated by FiLM. The attention runs either as the fused op
//! (`deltavla_kernels::attention`: WGSL kernels on wgpu, plain Burn on the CPU, hand-written backward) or,
//! with `model.fused_kernels = false`, as plain Burn ops on a dense additive bias (autodiff-derived
//! backward) — the baseline the fused path is tested against.
//!
//! # Shapes
//! - input `[B, S, D]`, output `[B, S, D]`

use burn::nn::{Gelu, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::softmax;
use deltavla_kernels::attention::{fused_masked_attention, AttentionLayout, GroupMask};

/// A model's attention mask: the group layout (built and checked once, with its tile classes) and which
/// implementation runs it.
#[derive(Debug, Clone)]
pub struct AttentionMask {
    layout: AttentionLayout,
    fused: bool,
}

impl AttentionMask {
    /// Contiguous groups of `sizes` tokens; `allowed[gq · G + gk]` says whether group gq may see group gk;
    /// scores are scaled by `1/sqrt(head_dim)`. The model's layouts let every group see itself, so no row
    /// is ever without a key; a layout that breaks this is a bug in the model code, not bad input.
    pub fn new(sizes: &[usize], allowed: Vec<bool>, head_dim: usize, fused: bool) -> Self {
        match GroupMask::from_sizes(sizes, allowed)
            .and_then(|groups| AttentionLayout::new(groups, head_dim))
        {
            Ok(layout) => AttentionMask { layout, fused },
            Err(err) => panic!("the model's attention layout is invalid: {err}"),
        }
    }

    pub fn allows(&self, query: usize, key: usize) -> bool {
        self.layout.mask().allows(query, key)
    }

    pub fn seq(&self) -> usize {
        self.layout.seq()
    }

    /// What one forward pass needs: the fused op's layout or the dense bias tensor on `device`.
    pub fn prepare(&self, device: &Device) -> PreparedMask {
        if self.fused {
            return PreparedMask::Fused(self.layout.clone());
        }
        let s = self.seq();
        let values: Vec<f32> = (0..s * s)
            .map(|p| if self.allows(p / s, p % s) { 0.0 } else { -1e9 })
            .collect();
        PreparedMask::Dense(Tensor::from_data(TensorData::new(values, [s, s]), device))
    }
}

// One mask per model; the size difference between the variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum PreparedMask {
    Fused(AttentionLayout),
    /// `[S, S]`: 0 where attention is allowed, −1e9 where it is not.
    Dense(Tensor<2>),
}

#[derive(Module, Debug)]
pub struct Attention {
    qkv: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    pub fn new(dim: usize, heads: usize, device: &Device) -> Self {
        Attention {
            qkv: LinearConfig::new(dim, 3 * dim).init(device),
            out: LinearConfig::new(dim, dim).init(device),
            heads,
        }
    }

    pub fn forward(&self, x: Tensor<3>, mask: &PreparedMask) -> Tensor<3> {
        let [b, s, d] = x.dims();
        let h = self.heads;
        let hd = d / h;
        let qkv = self
            .qkv
            .forward(x)
            .reshape([b, s, 3, h, hd])
            .permute([2, 0, 3, 1, 4]);
        let q: Tensor<4> = qkv.clone().slice_dim(0, 0..1).reshape([b, h, s, hd]);
        let k: Tensor<4> = qkv.clone().slice_dim(0, 1..2).reshape([b, h, s, hd]);
        let v: Tensor<4> = qkv.slice_dim(0, 2..3).reshape([b, h, s, hd]);
        let context = match mask {
            PreparedMask::Fused(layout) => match fused_masked_attention(q, k, v, layout) {
                Ok(context) => context,
                // Shapes come from the model's own config, checked against the layout when it was built.
                Err(err) => panic!("fused attention: {err}"),
            },
            PreparedMask::Dense(bias) => {
                let scores = q
                    .matmul(k.swap_dims(2, 3))
                    .mul_scalar(1.0 / (hd as f64).sqrt());
                let scores = scores + bias.clone().unsqueeze::<4>();
                softmax(scores, 3).matmul(v)
            }
        };
        self.out.forward(context.swap_dims(1, 2).reshape([b, s, d]))
    }
}

#[derive(Module, Debug)]
pub struct FeedForward {
    up: Linear,
    down: Linear,
    act: Gelu,
}

impl FeedForward {
    pub fn new(dim: usize, device: &Device) -> Self {
        FeedForward {
            up: LinearConfig::new(dim, 2 * dim).init(device),
            down: LinearConfig::new(2 * dim, dim).init(device),
            act: Gelu::new(),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.down.forward(self.act.forward(self.up.forward(x)))
    }
}

/// A block with one shared attention and `experts` feed-forward networks; `selectors` pick each token's
/// FFN. An optional FiLM `(scale, shift)` `[B, 1, D]` modulates expert 0's normed input, as Eq. 3 writes
/// it: FFN-R((1 + γ(I)) ⊙ x + β(I)).
#[derive(Module, Debug)]
pub struct ExpertBlock {
    norm1: LayerNorm,
    attention: Attention,
    norm2: LayerNorm,
    experts: Vec<FeedForward>,
}

impl ExpertBlock {
    pub fn new(dim: usize, heads: usize, experts: usize, device: &Device) -> Self {
        ExpertBlock {
            norm1: LayerNormConfig::new(dim).init(device),
            attention: Attention::new(dim, heads, device),
            norm2: LayerNormConfig::new(dim).init(device),
            experts: (0..experts)
                .map(|_| FeedForward::new(dim, device))
                .collect(),
        }
    }

    /// `selectors[e]` is `[1, S, 1]`, 1 for the tokens of expert e.
    pub fn forward(
        &self,
        x: Tensor<3>,
        mask: &PreparedMask,
        selectors: &[Tensor<3>],
        film: Option<(Tensor<3>, Tensor<3>)>,
    ) -> Tensor<3> {
        let x = x.clone() + self.attention.forward(self.norm1.forward(x), mask);
        let normed = self.norm2.forward(x.clone());
        let mut update = Tensor::zeros(x.dims(), &x.device());
        for (e, (expert, selector)) in self.experts.iter().zip(selectors).enumerate() {
            let input = match (e, film.clone()) {
                (0, Some((scale, shift))) => normed.clone() * scale.add_scalar(1.0) + shift,
                _ => normed.clone(),
            };
            update = update + expert.forward(input) * selector.clone();
        }
        x + update
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn film_modulates_the_input_of_the_first_expert() {
        let device = Device::flex();
        device.seed(3);
        let (b, s, d) = (2, 4, 8);
        let block = ExpertBlock::new(d, 2, 2, &device);
        let mask = AttentionMask::new(&[s], vec![true], d / 2, false).prepare(&device);
        let x = Tensor::<3>::random([b, s, d], burn::tensor::Distribution::Default, &device);
        // Tokens 0 and 1 use expert 0 (FFN-R), tokens 2 and 3 expert 1.
        let pick = |first: bool| {
            let v: Vec<f32> = (0..s)
                .map(|i| f32::from(u8::from((i < 2) == first)))
                .collect();
            Tensor::<3>::from_data(TensorData::new(v, [1, s, 1]), &device)
        };
        // γ = −1, β = 0: (1 + γ) ⊙ x + β is 0, so every FFN-R token gets the same update FFN-R(0),
        // whatever its value. (Modulating the output instead would make that update 0.)
        let scale = Tensor::<3>::ones([b, 1, d], &device).neg();
        let shift = Tensor::<3>::zeros([b, 1, d], &device);
        let out = block.forward(
            x.clone(),
            &mask,
            &[pick(true), pick(false)],
            Some((scale, shift)),
        );
        let residual = x.clone() + block.attention.forward(block.norm1.forward(x), &mask);
        let update = (out - residual).try_into_vec_as::<f32>().unwrap();
        let token = |bi: usize, i: usize| update[(bi * s + i) * d..(bi * s + i + 1) * d].to_vec();
        let zero_input = block.experts[0]
            .forward(Tensor::<3>::zeros([1, 1, d], &device))
            .try_into_vec_as::<f32>()
            .unwrap();
        for bi in 0..b {
            for i in 0..2 {
                let got = token(bi, i);
                assert!(
                    got.iter()
                        .zip(&zero_input)
                        .all(|(a, e)| (a - e).abs() < 1e-5),
                    "{got:?} vs {zero_input:?}"
                );
            }
            assert_ne!(
                token(bi, 2),
                token(bi, 3),
                "FFN-W tokens keep their own updates"
            );
        }
    }
}
