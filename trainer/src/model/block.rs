//! A pre-norm transformer block whose attention takes a dense boolean permission matrix (true = may attend)
//! and whose feed-forward network can be chosen per token (expert FFNs) and modulated by FiLM.
//!
//! # Shapes
//! - input `[B, S, D]`, permission `[S, S]`, output `[B, S, D]`

use burn::nn::{Gelu, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::softmax;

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

    /// `bias` is `[S, S]`: 0 where attention is allowed, a large negative number where it is not.
    pub fn forward(&self, x: Tensor<3>, bias: Tensor<2>) -> Tensor<3> {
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
        let scores = q
            .matmul(k.swap_dims(2, 3))
            .mul_scalar(1.0 / (hd as f64).sqrt());
        let scores = scores + bias.unsqueeze::<4>();
        let context = softmax(scores, 3).matmul(v);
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

/// The additive attention bias of a permission matrix: 0 where allowed, −1e9 where forbidden.
pub fn attention_bias(allowed: &[bool], seq: usize, device: &Device) -> Tensor<2> {
    let values: Vec<f32> = allowed
        .iter()
        .map(|&a| if a { 0.0 } else { -1e9 })
        .collect();
    Tensor::from_data(TensorData::new(values, [seq, seq]), device)
}

/// A block with one shared attention and `experts` feed-forward networks; `expert_of[token]` picks each
/// token's FFN. An optional FiLM `(scale, shift)` `[B, D]` modulates expert 0's output.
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
        bias: Tensor<2>,
        selectors: &[Tensor<3>],
        film: Option<(Tensor<3>, Tensor<3>)>,
    ) -> Tensor<3> {
        let x = x.clone() + self.attention.forward(self.norm1.forward(x), bias);
        let normed = self.norm2.forward(x.clone());
        let mut update = Tensor::zeros(x.dims(), &x.device());
        for (e, (expert, selector)) in self.experts.iter().zip(selectors).enumerate() {
            let mut out = expert.forward(normed.clone());
            if let (0, Some((scale, shift))) = (e, film.clone()) {
                out = out * scale.add_scalar(1.0) + shift;
            }
            update = update + out * selector.clone();
        }
        x + update
    }
}
