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
    /// The proprioceptive state → one token (`model.proprioception`).
    state: Option<Linear>,
    /// The wrist camera's patches → tokens (`model.wrist_camera`).
    wrist: Option<Linear>,
    #[module(skip)]
    patch: usize,
    variation: Option<Param<Tensor<2>>>,
    actions: Param<Tensor<2>>,
    /// Learned positions of the whole sequence `[S, D]`.
    position: Param<Tensor<2>>,
    blocks: Vec<ExpertBlock>,
    norm: LayerNorm,
    action_head: Linear,
    variation_head: Linear,
    #[module(skip)]
    mask: AttentionMask,
    sizes: Vec<usize>,
    #[module(skip)]
    groups: Vec<Group>,
}

/// The policy's token groups.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    Region,
    Semantic,
    Depth,
    Instruction,
    State,
    Wrist,
    /// The variation tokens of the semantic, depth and region priors.
    VarSemantic,
    VarDepth,
    VarRegion,
    /// One variation group for every modality (`ablation.separated_variation = false`, Table IX).
    VarShared,
    Action,
}

impl Group {
    fn is_prior(self) -> bool {
        matches!(
            self,
            Group::Region
                | Group::Semantic
                | Group::Depth
                | Group::Instruction
                | Group::State
                | Group::Wrist
        )
    }

    fn is_variation(self) -> bool {
        matches!(
            self,
            Group::VarSemantic | Group::VarDepth | Group::VarRegion | Group::VarShared
        )
    }

    /// The world-prior group a variation group models.
    fn prior_of(self) -> Option<Group> {
        match self {
            Group::VarSemantic => Some(Group::Semantic),
            Group::VarDepth => Some(Group::Depth),
            Group::VarRegion => Some(Group::Region),
            _ => None,
        }
    }
}

/// The policy's inputs besides world knowledge and instruction, each used when its switch is on.
#[derive(Debug, Clone, Default)]
pub struct Extras {
    /// `[B, state_dim]`.
    pub state: Option<Tensor<2>>,
    /// The wrist camera's frames `[B, 3, S, S]` in [0, 1].
    pub wrist: Option<Tensor<4>>,
}

/// Which optional token groups the policy has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Inputs {
    pub state: bool,
    pub wrist: bool,
    /// Variation tokens (off: Table V "w/o LWVQ").
    pub variation: bool,
    /// One shared variation group instead of one per modality (Table IX).
    pub shared_variation: bool,
    /// The semantic and depth cues (off: Table VI removes their world tokens and variation groups).
    pub semantic: bool,
    pub depth: bool,
}

impl Inputs {
    pub fn new(model: &ModelConfig, ablation: &AblationConfig) -> Inputs {
        Inputs {
            state: model.proprioception,
            wrist: model.wrist_camera,
            variation: ablation.lwvq,
            shared_variation: !ablation.separated_variation,
            semantic: ablation.semantic_cues,
            depth: ablation.depth_cues,
        }
    }

    /// Everything the paper's policy has (no state).
    #[cfg(test)]
    pub fn paper() -> Inputs {
        Inputs {
            state: false,
            wrist: false,
            variation: true,
            shared_variation: false,
            semantic: true,
            depth: true,
        }
    }
}

/// The groups in sequence order: world knowledge (region, semantic, depth), instruction, the state when
/// used, the variation groups (semantic, depth, region), the action tokens; absent inputs drop out.
pub fn groups(inputs: Inputs) -> Vec<Group> {
    let mut groups = vec![Group::Region];
    groups.extend(inputs.semantic.then_some(Group::Semantic));
    groups.extend(inputs.depth.then_some(Group::Depth));
    groups.push(Group::Instruction);
    groups.extend(inputs.state.then_some(Group::State));
    groups.extend(inputs.wrist.then_some(Group::Wrist));
    if inputs.variation && inputs.shared_variation {
        groups.push(Group::VarShared);
    } else if inputs.variation {
        groups.extend(inputs.semantic.then_some(Group::VarSemantic));
        groups.extend(inputs.depth.then_some(Group::VarDepth));
        groups.push(Group::VarRegion);
    }
    groups.push(Group::Action);
    groups
}

fn group_size(group: Group, model: &ModelConfig, chunk: usize, image_size: usize) -> usize {
    match group {
        Group::Wrist => (image_size / model.patch.max(1)).pow(2),
        Group::Region => model.region_tokens,
        Group::Semantic | Group::Depth => model.world_tokens,
        Group::Instruction => MAX_TOKENS,
        Group::State => 1,
        Group::VarSemantic | Group::VarDepth | Group::VarRegion | Group::VarShared => {
            model.variation_tokens
        }
        Group::Action => chunk,
    }
}

/// CV-Atten's group-permission matrix, `allowed[gq · G + gk]`: priors (world knowledge, instruction,
/// state) see only priors; a variation group sees itself, the instruction and its own prior
/// (`separated = false`: the variation groups form one group that sees every prior); action tokens see
/// everything. `cv_atten = false` (Table V): every token sees every token.
pub fn permissions(groups: &[Group], separated: bool, cv_atten: bool) -> Vec<bool> {
    let allowed = |q: Group, k: Group| -> bool {
        if !cv_atten || q == Group::Action {
            return true;
        }
        if q.is_prior() {
            return k.is_prior();
        }
        if separated {
            k == q || k == Group::Instruction || Some(k) == q.prior_of()
        } else {
            k.is_prior() || k.is_variation()
        }
    };
    groups
        .iter()
        .flat_map(|&q| groups.iter().map(move |&k| allowed(q, k)))
        .collect()
}

impl Policy {
    pub fn new(
        model: &ModelConfig,
        ablation: &AblationConfig,
        chunk: usize,
        action_dim: usize,
        state_dim: usize,
        image_size: usize,
        device: &Device,
    ) -> Self {
        let inputs = Inputs::new(model, ablation);
        let groups = groups(inputs);
        let sizes: Vec<usize> = groups
            .iter()
            .map(|&g| group_size(g, model, chunk, image_size))
            .collect();
        let variation_dim = match ablation.variation {
            VariationKind::Future => model.dim,
            _ => model.codebook_dim,
        };
        let normal = burn::tensor::Distribution::Normal(0.0, 0.02);
        let param = |shape: [usize; 2]| Param::from_tensor(Tensor::random(shape, normal, device));
        Policy {
            instruction: EmbeddingConfig::new(VOCAB, model.dim).init(device),
            state: model
                .proprioception
                .then(|| LinearConfig::new(state_dim.max(1), model.dim).init(device)),
            wrist: model
                .wrist_camera
                .then(|| LinearConfig::new(3 * model.patch * model.patch, model.dim).init(device)),
            patch: model.patch,
            variation: ablation.lwvq.then(|| {
                let kinds = if inputs.shared_variation {
                    1
                } else {
                    1 + usize::from(inputs.semantic) + usize::from(inputs.depth)
                };
                param([kinds * model.variation_tokens, model.dim])
            }),
            actions: param([chunk, model.dim]),
            position: param([sizes.iter().sum(), model.dim]),
            blocks: (0..model.policy_depth)
                .map(|_| ExpertBlock::new(model.dim, model.heads, 1, device))
                .collect(),
            norm: LayerNormConfig::new(model.dim).init(device),
            action_head: LinearConfig::new(model.dim, action_dim).init(device),
            variation_head: LinearConfig::new(model.dim, variation_dim).init(device),
            mask: AttentionMask::new(
                &sizes,
                permissions(&groups, ablation.separated_variation, ablation.cv_atten),
                model.dim / model.heads,
                model.fused_kernels,
            ),
            sizes,
            groups,
        }
    }

    /// Start and end of a group in the sequence.
    fn span(&self, group: Group) -> Option<std::ops::Range<usize>> {
        let i = self.groups.iter().position(|&g| g == group)?;
        let start: usize = self.sizes[..i].iter().sum();
        Some(start..start + self.sizes[i])
    }

    /// Predicted action chunk `[B, K, A]` and variation `[B, G·V, C']` over the variation groups present
    /// (order: semantic, depth, region; `None` with LWVQ ablated). `state` is `[B, state_dim]`, used with `model.proprioception`.
    pub fn forward(
        &self,
        knowledge: &WorldKnowledge,
        tokens: Tensor<2, Int>,
        extras: Extras,
    ) -> (Tensor<3>, Option<Tensor<3>>) {
        let [b, _, d] = knowledge.region.dims();
        let device = knowledge.region.device();
        let batched = |p: &Param<Tensor<2>>| {
            let n = p.val().dims()[0];
            p.val().unsqueeze::<3>().expand([b, n, d])
        };
        let mut parts = vec![knowledge.region.clone()];
        if self.groups.contains(&Group::Semantic) {
            parts.push(knowledge.semantic.clone());
        }
        if self.groups.contains(&Group::Depth) {
            parts.push(knowledge.depth.clone());
        }
        parts.push(self.instruction.forward(tokens));
        if let (Some(project), Some(state)) = (&self.state, extras.state) {
            parts.push(project.forward(state).unsqueeze_dim::<3>(1));
        }
        if let (Some(embed), Some(images)) = (&self.wrist, extras.wrist) {
            let [_, _, size, _] = images.dims();
            let (p, n) = (self.patch, size / self.patch);
            let patches = images
                .reshape([b, 3, n, p, n, p])
                .permute([0, 2, 4, 1, 3, 5])
                .reshape([b, n * n, 3 * p * p]);
            parts.push(embed.forward(patches));
        }
        if let Some(variation) = &self.variation {
            parts.push(batched(variation));
        }
        parts.push(batched(&self.actions));
        let mut x = Tensor::cat(parts, 1) + self.position.val().unsqueeze::<3>();
        let s: usize = self.sizes.iter().sum();
        let mask = self.mask.prepare(&device);
        let all = Tensor::<3>::ones([1, s, 1], &device);
        for block in &self.blocks {
            x = block.forward(x, &mask, std::slice::from_ref(&all), None);
        }
        let x = self.norm.forward(x);
        let variation_groups = [
            Group::VarSemantic,
            Group::VarDepth,
            Group::VarRegion,
            Group::VarShared,
        ];
        let first_variation = variation_groups.into_iter().find_map(|g| self.span(g));
        let last_variation = variation_groups
            .into_iter()
            .rev()
            .find_map(|g| self.span(g));
        let variation = match (first_variation, last_variation) {
            (Some(first), Some(last)) => Some(
                self.variation_head
                    .forward(x.clone().slice_dim(1, first.start..last.end)),
            ),
            _ => None,
        };
        let actions = self.span(Group::Action).map_or_else(
            || unreachable!("the layout always ends with the action tokens"),
            |span| self.action_head.forward(x.slice_dim(1, span)),
        );
        (actions, variation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's layout's permissions (eight groups, no state).
    fn cv_atten(separated: bool) -> Vec<bool> {
        permissions(&groups(Inputs::paper()), separated, true)
    }

    #[test]
    fn cv_atten_follows_the_paper() {
        let mask = AttentionMask::new(&[1, 1, 1, 1, 1, 1, 1, 1], cv_atten(true), 8, true);
        assert_eq!(groups(Inputs::paper()).len(), 8);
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

    #[test]
    fn ablations_change_the_layout_and_the_mask() {
        // No CV-Atten: every token sees every token.
        assert!(permissions(&groups(Inputs::paper()), true, false)
            .iter()
            .all(|&a| a));
        // No LWVQ: no variation groups. With the state: one more prior group, seen by the priors.
        let no_lwvq = Inputs {
            variation: false,
            ..Inputs::paper()
        };
        assert_eq!(groups(no_lwvq).len(), 5);
        // No depth cue: its world tokens and its variation group are gone, not zeroed.
        let no_depth = groups(Inputs {
            depth: false,
            ..Inputs::paper()
        });
        assert!(!no_depth.contains(&Group::Depth) && !no_depth.contains(&Group::VarDepth));
        assert_eq!(no_depth.len(), 6);
        // Shared variation (Table IX): one variation group, which sees every prior.
        let shared = groups(Inputs {
            shared_variation: true,
            ..Inputs::paper()
        });
        assert_eq!(shared.iter().filter(|g| g.is_variation()).count(), 1);
        let allowed = permissions(&shared, false, true);
        let (g, v) = (
            shared.len(),
            shared.iter().position(|&g| g == Group::VarShared).unwrap(),
        );
        assert!((0..4).all(|k| allowed[v * g + k]));
        let with_state = groups(Inputs {
            state: true,
            ..Inputs::paper()
        });
        let state = with_state.iter().position(|&g| g == Group::State).unwrap();
        let allowed = permissions(&with_state, true, true);
        let g = with_state.len();
        let region = 0;
        assert!(allowed[region * g + state] && allowed[state * g + region]);
        assert!(
            !allowed[state * g + state + 1],
            "the state does not see variation tokens"
        );
    }
}
