//! PWKE inside a pretrained featurizer (the paper's §3.2 on OpenVLA's DINOv2 and SigLIP): learnable region
//! tokens T_r and world tokens T_w are appended to the featurizer's own tokens and the sequence
//! `[observation, T_r, T_w]` runs through the pretrained blocks (up to OpenVLA's feature block) with
//! - the Eq. 2 mask in every self-attention: region tokens may not attend to world tokens (everything else
//!   is allowed; `bidirectional` lifts the one restriction for Table VII's ablation);
//! - two expert FFNs per block (Eq. 3): FFN-R, the block's pretrained MLP, for observation and region
//!   tokens, its normed input FiLM-modulated by the instruction, `(1 + γ(I)) ⊙ x + β(I)`; and FFN-W, a
//!   copy of the same pretrained MLP made when PWKE is attached, for the world tokens.
//!
//! The outputs are the final region and world tokens (raw block outputs, as OpenVLA's features are); the
//! observation tokens are discarded, as the paper says. γ and β come from the caller (one instruction
//! embedding for both encoders), so this module holds only what lives in the encoder.
//!
//! # Shapes
//! - input `[B, 3, img, img]`, FiLM `(γ, β)` each `[B, 1, C]`
//! - output `(region [B, R, C], world [B, W, C])`

use burn::module::Param;
use burn::prelude::*;
use deltavla_kernels::attention::{AttentionLayout, GroupMask};

use crate::lora::{gaussian, AdaptedLinear};
use crate::timm_vit::{Mlp, TimmVit};

/// How many knowledge tokens an encoder gets and how they are initialised.
#[derive(Debug, Clone, PartialEq)]
pub struct PwkeTokens {
    pub region: usize,
    pub world: usize,
    /// Standard deviation of the tokens' initial values (drawn from a seeded normal).
    pub init_std: f64,
    pub seed: u64,
    /// Table VII's ablation: region tokens may also attend to world tokens.
    pub bidirectional: bool,
}

/// A pretrained featurizer with PWKE's tokens and experts.
#[derive(Module, Debug)]
pub struct PwkeVit {
    vit: TimmVit,
    region: Param<Tensor<2>>,
    world: Param<Tensor<2>>,
    /// FFN-W of each computed block.
    world_ffn: Vec<Mlp>,
    #[module(skip)]
    layout: AttentionLayout,
}

impl PwkeVit {
    /// Attaches PWKE to `vit` (whose pretrained tensors the caller freezes or adapts): fresh tokens and,
    /// per block, FFN-W as a trainable copy of the block's MLP keyed `<prefix>.blocks.N.ffn_w`.
    pub fn attach(vit: TimmVit, prefix: &str, tokens: &PwkeTokens) -> PwkeVit {
        let device = vit.device();
        let c = vit.dim();
        let token = |n: usize, salt: u64| {
            Param::from_tensor(Tensor::<2>::from_data(
                TensorData::new(gaussian(n * c, tokens.init_std, tokens.seed ^ salt), [n, c]),
                &device,
            ))
        };
        let world_ffn = (vit.blocks().iter().enumerate())
            .map(|(i, block)| block.mlp().copied(&format!("{prefix}.blocks.{i}.ffn_w")))
            .collect();
        let observation = vit.prefix_tokens() + vit.patches();
        let layout = pwke_layout(
            observation,
            tokens.region,
            tokens.world,
            tokens.bidirectional,
            c / vit.heads(),
        );
        PwkeVit {
            region: token(tokens.region, 0x5eed_0001),
            world: token(tokens.world, 0x5eed_0002),
            world_ffn,
            layout,
            vit,
        }
    }

    /// Replaces the region `[R, C]` and world `[W, C]` tokens (same counts).
    pub fn set_tokens(&mut self, region: Tensor<2>, world: Tensor<2>) {
        debug_assert_eq!(region.dims(), self.region.val().dims());
        debug_assert_eq!(world.dims(), self.world.val().dims());
        self.region = Param::from_tensor(region);
        self.world = Param::from_tensor(world);
    }

    pub fn vit(&self) -> &TimmVit {
        &self.vit
    }

    /// Every token after the computed blocks, `[B, prefix + N + R + W, C]`.
    pub fn forward_all(&self, x: Tensor<4>, film: Option<(Tensor<3>, Tensor<3>)>) -> Tensor<3> {
        let observation = self.vit.prepare_tokens(x);
        let [b, n, c] = observation.dims();
        let r = self.region.val().dims()[0];
        let w = self.world.val().dims()[0];
        let mut parts = vec![observation];
        if r > 0 {
            parts.push(self.region.val().unsqueeze::<3>().expand([b, r, c]));
        }
        if w > 0 {
            parts.push(self.world.val().unsqueeze::<3>().expand([b, w, c]));
        }
        let mut x = Tensor::cat(parts, 1);
        for (block, world_ffn) in self.vit.blocks().iter().zip(&self.world_ffn) {
            x = block.forward_streams(x, &self.layout, n + r, film.as_ref(), world_ffn);
        }
        x
    }

    /// The final region and world tokens.
    pub fn forward(
        &self,
        x: Tensor<4>,
        film: Option<(Tensor<3>, Tensor<3>)>,
    ) -> (Tensor<3>, Tensor<3>) {
        let all = self.forward_all(x, film);
        let s = all.dims()[1];
        let w = self.world.val().dims()[0];
        let r = self.region.val().dims()[0];
        (
            all.clone().slice_dim(1, s - w - r..s - w),
            all.slice_dim(1, s - w..s),
        )
    }

    /// The PWKE tokens' parameter ids and the FFN-W layers (what PWKE adds to the pretrained encoder).
    pub fn added_linears(&self) -> Vec<&AdaptedLinear> {
        self.world_ffn.iter().flat_map(|m| m.linears()).collect()
    }

    pub fn token_param_ids(&self) -> [burn::module::ParamId; 2] {
        [self.region.id, self.world.id]
    }
}

/// Groups `[observation, region, world]`; only region → world is forbidden (unless `bidirectional`).
pub fn pwke_layout(
    observation: usize,
    region: usize,
    world: usize,
    bidirectional: bool,
    head_dim: usize,
) -> AttentionLayout {
    let allowed = (0..9)
        .map(|k| bidirectional || !(k / 3 == 1 && k % 3 == 2))
        .collect();
    let built = GroupMask::from_sizes(&[observation, region, world], allowed)
        .and_then(|mask| AttentionLayout::new(mask, head_dim));
    match built {
        Ok(layout) => layout,
        // Every group may attend to the observation tokens: no row is ever without a key.
        Err(err) => panic!("PWKE layout: {err}"),
    }
}
