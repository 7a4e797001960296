//! The policy: one transformer over [world knowledge W_t (region, semantic, depth), instruction, variation
//! tokens (V per modality), action tokens (K)] with the CV-Atten mask — world and instruction tokens see only
//! each other, each variation group sees itself, the instruction and its own world-prior group, action
//! tokens see everything — and parallel decoding of the K actions. Loss: L1 on the action chunk +
//! λ_var · MSE of the variation tokens to the frozen LWVQ targets.
//!
//! # Shapes
//! - world knowledge `[B, R|W, D]`, tokens `[B, L]` → actions `[B, K, A]`, variation `[B, 3, V, C']`

use burn::module::Param;
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;

use super::block::{AttentionMask, ExpertBlock};
use super::pwke::WorldKnowledge;
use crate::manifest::{AblationConfig, ModelConfig, VariationKind};
use crate::tokenizer::{MAX_TOKENS, VOCAB};

#[derive(Module, Debug)]
pub struct Policy {
    instruction: Embedding,
    variation: Param<Tensor<2>>,
    actions: Param<Tensor<2>>,
    blocks: Vec<ExpertBlock>,
    norm: LayerNorm,
    action_head: Linear,
    variation_head: Linear,
    #[module(skip)]
    mask: AttentionMask,
    sizes: Vec<usize>,
}

/// Group sizes in sequence order: region, semantic, depth world tokens, instruction, variation
/// (semantic, depth, region), action.
fn layout(model: &ModelConfig, chunk: usize) -> Vec<usize> {
    let v = model.variation_tokens;
    vec![
        model.region_tokens,
        model.world_tokens,
        model.world_tokens,
        MAX_TOKENS,
        v,
        v,
        v,
        chunk,
    ]
}

/// The CV-Atten permission matrix over those groups (`separated = false`: the three variation groups form
/// one group that sees every world-prior group).
/// CV-Atten's group-permission matrix, `[8 × 8]`: `allowed[gq · 8 + gk]`.
pub fn cv_atten(separated: bool) -> Vec<bool> {
    // Group indices: 0 region, 1 semantic, 2 depth, 3 instruction, 4 var-semantic, 5 var-depth, 6 var-region, 7 action.
    let allowed_groups = |gq: usize, gk: usize| -> bool {
        match gq {
            0..=3 => gk <= 3,
            4..=6 => {
                let own_prior = match gq {
                    4 => 1,
                    5 => 2,
                    _ => 0,
                };
                if separated {
                    gk == gq || gk == 3 || gk == own_prior
                } else {
                    gk <= 3 || (4..=6).contains(&gk)
                }
            }
            _ => true,
        }
    };
    (0..64).map(|k| allowed_groups(k / 8, k % 8)).collect()
}

impl Policy {
    pub fn new(
        model: &ModelConfig,
        ablation: &AblationConfig,
        chunk: usize,
        action_dim: usize,
        device: &Device,
    ) -> Self {
        let sizes = layout(model, chunk);
        let variation_dim = match ablation.variation {
            VariationKind::Future => model.dim,
            _ => model.codebook_dim,
        };
        let normal = burn::tensor::Distribution::Normal(0.0, 0.02);
        Policy {
            instruction: EmbeddingConfig::new(VOCAB, model.dim).init(device),
            variation: Param::from_tensor(Tensor::random(
                [3 * model.variation_tokens, model.dim],
                normal,
                device,
            )),
            actions: Param::from_tensor(Tensor::random([chunk, model.dim], normal, device)),
            blocks: (0..model.policy_depth)
                .map(|_| ExpertBlock::new(model.dim, model.heads, 1, device))
                .collect(),
            norm: LayerNormConfig::new(model.dim).init(device),
            action_head: LinearConfig::new(model.dim, action_dim).init(device),
            variation_head: LinearConfig::new(model.dim, variation_dim).init(device),
            mask: AttentionMask::new(
                &sizes,
                cv_atten(ablation.separated_variation),
                model.dim / model.heads,
                model.fused_kernels,
            ),
            sizes,
        }
    }

    /// Predicted action chunk `[B, K, A]` and variation `[B, 3·V, C']` (order: semantic, depth, region).
    pub fn forward(
        &self,
        knowledge: &WorldKnowledge,
        tokens: Tensor<2, Int>,
    ) -> (Tensor<3>, Tensor<3>) {
        let [b, _, d] = knowledge.region.dims();
        let device = knowledge.region.device();
        let instruction = self.instruction.forward(tokens);
        let variation =
            self.variation
                .val()
                .unsqueeze::<3>()
                .expand([b, self.variation.val().dims()[0], d]);
        let actions =
            self.actions
                .val()
                .unsqueeze::<3>()
                .expand([b, self.actions.val().dims()[0], d]);
        let mut x = Tensor::cat(
            vec![
                knowledge.region.clone(),
                knowledge.semantic.clone(),
                knowledge.depth.clone(),
                instruction,
                variation,
                actions,
            ],
            1,
        );
        let s: usize = self.sizes.iter().sum();
        let mask = self.mask.prepare(&device);
        let all = Tensor::<3>::ones([1, s, 1], &device);
        for block in &self.blocks {
            x = block.forward(x, &mask, std::slice::from_ref(&all), None);
        }
        let x = self.norm.forward(x);
        let variation_start: usize = self.sizes[..4].iter().sum();
        let action_start: usize = self.sizes[..7].iter().sum();
        let variation = self
            .variation_head
            .forward(x.clone().slice_dim(1, variation_start..action_start));
        let actions = self.action_head.forward(x.slice_dim(1, action_start..s));
        (actions, variation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cv_atten_follows_the_paper() {
        let mask = AttentionMask::new(&[1, 1, 1, 1, 1, 1, 1, 1], cv_atten(true), 8, true);
        let can = |q: usize, k: usize| mask.allows(q, k);
        assert!(
            can(0, 3) && !can(0, 4) && !can(3, 7),
            "priors and instruction never see variation or actions"
        );
        assert!(
            can(4, 1) && can(4, 3) && can(4, 4) && !can(4, 2) && !can(4, 5),
            "semantic variation sees its prior"
        );
        assert!(
            can(6, 0) && !can(6, 1),
            "region variation sees region tokens"
        );
        assert!((0..8).all(|k| can(7, k)), "actions see everything");
    }
}
