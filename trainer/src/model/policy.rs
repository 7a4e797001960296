//! The policy: one transformer over [world knowledge W_t (region, semantic, depth), instruction, variation
//! tokens (V per modality), action tokens (K)] with the CV-Atten mask — world and instruction tokens see only
//! each other, each variation group sees itself, the instruction and its own world-prior group, action
//! tokens see everything — and parallel decoding of the K actions. Instruction padding is a group of its
//! own that only sees itself and that no other token sees: the policy keeps one mask layout per
//! instruction length and runs the samples of each length together, so padding is masked exactly with
//! the group-mask attention op (which takes one layout per call). Loss: L1 on the action chunk +
//! λ_var · MSE of the variation tokens to the frozen LWVQ targets.
//!
//! # Shapes
//! - world knowledge `[B, R|W, D]`, tokens `[B, L]` → actions `[B, K, A]`, variation `[B, 3, V, C']`

use burn::module::Param;
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use deltavla_models::Llama;

use super::block::{AttentionMask, ExpertBlock};
use super::label_decoder::{DecoderShape, LabelDecoder};
use super::lm_core::LmCore;
use super::pwke::WorldKnowledge;
use crate::manifest::{AblationConfig, ModelConfig, VariationKind};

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
    /// OpenVLA's language model in place of `blocks` (`model.backbone = "openvla"`).
    lm: Option<LmCore>,
    norm: LayerNorm,
    action_head: Linear,
    variation_head: Linear,
    /// Table IX "future": decoders from the variation tokens to the label maps at t+n.
    future_motion: Option<LabelDecoder>,
    future_depth: Option<LabelDecoder>,
    future_semantics: Option<LabelDecoder>,
    /// The mask of the layout whose instruction has `l` real tokens is `masks[l - 1]`.
    #[module(skip)]
    masks: Vec<AttentionMask>,
    /// Group sizes with the instruction group whole (padding included), for positions and spans.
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
    /// The instruction's padding: sees only itself, seen by nothing else.
    Padding,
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

/// What the policy is built for besides the manifest: the data's sizes and the tokenizer's rows.
#[derive(Debug, Clone, Copy)]
pub struct PolicyShape {
    /// K, the action chunk.
    pub chunk: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub image_size: usize,
    /// Rows of the instruction embedding (the tokenizer's vocabulary + padding).
    pub vocab_rows: usize,
    /// The label maps at t+n that Table IX's "future" regresses (`None` for the other variations).
    pub future: Option<FutureMaps>,
}

/// The label maps Table IX's "future" decodes the variation tokens to: cells (and channels) per map, `None`
/// for a label the shards lack or whose cue is removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FutureMaps {
    pub motion: Option<usize>,
    pub depth: Option<usize>,
    pub semantics: Option<(usize, usize)>,
}

/// The decoded label maps at t+n, each `[B, cells · channels]` (semantics cell-major).
#[derive(Debug, Clone)]
pub struct FutureLabels {
    pub motion: Option<Tensor<2>>,
    pub depth: Option<Tensor<2>>,
    pub semantics: Option<Tensor<2>>,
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
        Group::Instruction => model.instruction_tokens,
        Group::Padding => 0,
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
        if q == Group::Padding || k == Group::Padding {
            return q == k;
        }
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

/// `groups` / `sizes` with the instruction group cut to its `real` tokens and a padding group after it
/// (when there is padding).
fn with_padding(groups: &[Group], sizes: &[usize], real: usize) -> (Vec<Group>, Vec<usize>) {
    let (mut layout_groups, mut layout_sizes) = (Vec::new(), Vec::new());
    for (&group, &size) in groups.iter().zip(sizes) {
        if group == Group::Instruction {
            layout_groups.push(Group::Instruction);
            layout_sizes.push(real);
            if size > real {
                layout_groups.push(Group::Padding);
                layout_sizes.push(size - real);
            }
        } else {
            layout_groups.push(group);
            layout_sizes.push(size);
        }
    }
    (layout_groups, layout_sizes)
}

impl Policy {
    /// The transformer blocks over `x` `[B, S, D]`, each sample under the layout of its instruction length:
    /// the samples of one length run together, and the outputs come back in batch order.
    fn blocks_by_length(
        &self,
        x: Tensor<3>,
        lengths: &[usize],
        instruction: Option<Tensor<3>>,
    ) -> Tensor<3> {
        let device = x.device();
        let s: usize = self.sizes.iter().sum();
        let all = Tensor::<3>::ones([1, s, 1], &device);
        let span = self.span(Group::Instruction).unwrap_or(0..0);
        let run = |mut x: Tensor<3>, instruction: Option<Tensor<3>>, real: usize| {
            if let (Some(lm), Some(instruction)) = (&self.lm, instruction) {
                return lm.forward(x, real, span.clone(), instruction);
            }
            let mask = self.masks[real.clamp(1, self.masks.len()) - 1].prepare(&device);
            for block in &self.blocks {
                x = block.forward(x, &mask, std::slice::from_ref(&all), None);
            }
            x
        };
        let mut by_length: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for (sample, &real) in lengths.iter().enumerate() {
            by_length.entry(real).or_default().push(sample);
        }
        if by_length.len() == 1 {
            let real = by_length.keys().next().copied().unwrap_or(1);
            return run(x, instruction, real);
        }
        let as_index = |samples: &[usize]| {
            let values: Vec<i64> = samples.iter().map(|&i| i as i64).collect();
            Tensor::<1, Int>::from_data(TensorData::new(values, [samples.len()]), &device)
        };
        let mut order = Vec::with_capacity(lengths.len());
        let mut outputs = Vec::with_capacity(by_length.len());
        for (real, samples) in &by_length {
            let rows = as_index(samples);
            let instruction = instruction.clone().map(|i| i.select(0, rows.clone()));
            outputs.push(run(x.clone().select(0, rows), instruction, *real));
            order.extend_from_slice(samples);
        }
        // `order[j]` is the sample in row j of the concatenation; put each back at its place.
        let mut back = vec![0usize; order.len()];
        for (row, &sample) in order.iter().enumerate() {
            back[sample] = row;
        }
        Tensor::cat(outputs, 0).select(0, as_index(&back))
    }

    pub fn new(
        model: &ModelConfig,
        ablation: &AblationConfig,
        shape: PolicyShape,
        lm: Option<Llama>,
        device: &Device,
    ) -> Self {
        let PolicyShape {
            chunk,
            action_dim,
            state_dim,
            image_size,
            vocab_rows,
            future,
        } = shape;
        let inputs = Inputs::new(model, ablation);
        let groups = groups(inputs);
        let sizes: Vec<usize> = groups
            .iter()
            .map(|&g| group_size(g, model, chunk, image_size))
            .collect();
        let head_dim = model.dim / model.heads;
        let layouts: Vec<(Vec<usize>, Vec<bool>)> = (1..=model.instruction_tokens)
            .map(|real| {
                let (layout_groups, layout_sizes) = with_padding(&groups, &sizes, real);
                let allowed = permissions(
                    &layout_groups,
                    ablation.separated_variation,
                    ablation.cv_atten,
                );
                (layout_sizes, allowed)
            })
            .collect();
        let masks = (layouts.iter())
            .map(|(layout_sizes, allowed)| {
                AttentionMask::new(layout_sizes, allowed.clone(), head_dim, model.fused_kernels)
            })
            .collect();
        let lm = lm.map(|lm| LmCore::new(lm, model.dim, layouts, device));
        let variation_dim = match ablation.variation {
            VariationKind::Future => model.dim,
            _ => model.codebook_dim,
        };
        let future = future.filter(|_| ablation.lwvq);
        let decoder = |cells: usize, channels: usize| {
            let shape = DecoderShape::for_model(model, model.variation_tokens, cells, channels);
            LabelDecoder::new(shape, device)
        };
        let normal = burn::tensor::Distribution::Normal(0.0, 0.02);
        let param = |shape: [usize; 2]| Param::from_tensor(Tensor::random(shape, normal, device));
        Policy {
            instruction: EmbeddingConfig::new(vocab_rows, model.dim).init(device),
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
            // With the pretrained LM the from-scratch blocks are not built.
            blocks: (0..model.policy_depth)
                .filter(|_| lm.is_none())
                .map(|_| ExpertBlock::new(model.dim, model.heads, 1, device))
                .collect(),
            lm,
            norm: LayerNormConfig::new(model.dim).init(device),
            action_head: LinearConfig::new(model.dim, action_dim).init(device),
            variation_head: LinearConfig::new(model.dim, variation_dim).init(device),
            future_motion: future.and_then(|f| f.motion).map(|cells| decoder(cells, 1)),
            future_depth: future
                .and_then(|f| f.depth)
                .filter(|_| inputs.depth)
                .map(|cells| decoder(cells, 1)),
            future_semantics: future
                .and_then(|f| f.semantics)
                .filter(|_| inputs.semantic)
                .map(|(cells, channels)| decoder(cells, channels)),
            masks,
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

    /// Table IX "future": the label maps at t+n decoded from `variation` (the second output of `forward`),
    /// each from its modality's variation tokens (region → motion mask), or all from the shared group.
    pub fn future_labels(&self, variation: &Tensor<3>) -> FutureLabels {
        let first = [
            Group::VarSemantic,
            Group::VarDepth,
            Group::VarRegion,
            Group::VarShared,
        ]
        .into_iter()
        .find_map(|g| self.span(g))
        .map_or(0, |span| span.start);
        let decode = |decoder: &Option<LabelDecoder>, group: Group| {
            let decoder = decoder.as_ref()?;
            let span = self.span(group).or_else(|| self.span(Group::VarShared))?;
            let tokens = variation
                .clone()
                .slice_dim(1, span.start - first..span.end - first);
            let maps = decoder.forward(tokens);
            let [b, cells, channels] = maps.dims();
            Some(maps.reshape([b, cells * channels]))
        };
        FutureLabels {
            motion: decode(&self.future_motion, Group::VarRegion),
            depth: decode(&self.future_depth, Group::VarDepth),
            semantics: decode(&self.future_semantics, Group::VarSemantic),
        }
    }

    /// Predicted action chunk `[B, K, A]` and variation `[B, G·V, C']` over the variation groups present
    /// (order: semantic, depth, region; `None` with LWVQ ablated). `lengths[b]` is sample b's number of
    /// real instruction tokens (the rest of its row of `tokens` is padding).
    pub fn forward(
        &self,
        knowledge: &WorldKnowledge,
        tokens: Tensor<2, Int>,
        lengths: &[usize],
        extras: Extras,
    ) -> (Tensor<3>, Option<Tensor<3>>) {
        let [b, _, d] = knowledge.region.dims();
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
        // With the pretrained LM the instruction enters through its own token embedding (in `blocks_by_length`);
        // its span here only holds the place.
        let lm_instruction = self
            .lm
            .as_ref()
            .map(|lm| lm.embed_instruction(tokens.clone()));
        parts.push(match &lm_instruction {
            Some(_) => {
                let [_, l] = tokens.dims();
                Tensor::zeros([b, l, d], &knowledge.region.device())
            }
            None => self.instruction.forward(tokens),
        });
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
        let x = Tensor::cat(parts, 1) + self.position.val().unsqueeze::<3>();
        let x = self
            .norm
            .forward(self.blocks_by_length(x, lengths, lm_instruction));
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

    /// Sample outputs `[B, K·A]` of a small policy (state-free) on `tokens` with `lengths`.
    fn actions_of(
        policy: &Policy,
        knowledge: &WorldKnowledge,
        tokens: &[i64],
        lengths: &[usize],
    ) -> Vec<f32> {
        let device = knowledge.region.device();
        let b = lengths.len();
        let tokens = Tensor::<2, Int>::from_data(
            TensorData::new(tokens.to_vec(), [b, tokens.len() / b]),
            &device,
        );
        let (actions, _) = policy.forward(knowledge, tokens, lengths, Extras::default());
        actions.try_into_vec_as::<f32>().unwrap()
    }

    #[test]
    fn instruction_padding_is_invisible_to_every_other_token() {
        for fused in [true, false] {
            let device = Device::flex();
            device.seed(11);
            let model = ModelConfig {
                dim: 16,
                heads: 2,
                region_tokens: 3,
                world_tokens: 2,
                variation_tokens: 2,
                policy_depth: 2,
                instruction_tokens: 4,
                fused_kernels: fused,
                ..ModelConfig::default()
            };
            let shape = PolicyShape {
                chunk: 2,
                action_dim: 3,
                state_dim: 0,
                image_size: 16,
                vocab_rows: 12,
                future: None,
            };
            let policy = Policy::new(&model, &AblationConfig::default(), shape, None, &device);
            let random = |n: usize| {
                Tensor::<3>::random([2, n, 16], burn::tensor::Distribution::Default, &device)
            };
            let knowledge = WorldKnowledge {
                region: random(3),
                semantic: random(2),
                depth: random(2),
            };
            // Sample 0 has two real tokens, sample 1 three.
            let padded = actions_of(&policy, &knowledge, &[3, 4, 0, 0, 5, 6, 7, 0], &[2, 3]);
            // Whatever sits in the padding, the outputs are the same bits.
            let other_padding =
                actions_of(&policy, &knowledge, &[3, 4, 9, 11, 5, 6, 7, 2], &[2, 3]);
            assert_eq!(padded, other_padding, "fused = {fused}");
            // A sample's output does not depend on its batch-mates' instruction lengths.
            let first = |k: &Tensor<3>| k.clone().slice_dim(0, 0..1);
            let alone = WorldKnowledge {
                region: first(&knowledge.region),
                semantic: first(&knowledge.semantic),
                depth: first(&knowledge.depth),
            };
            let single = actions_of(&policy, &alone, &[3, 4, 0, 0], &[2]);
            for (a, b) in single.iter().zip(&padded[..single.len()]) {
                assert!(
                    (a - b).abs() < 1e-5,
                    "fused = {fused}: {single:?} vs {padded:?}"
                );
            }
            // Seen as real tokens, the same padding values do change the outputs.
            let unmasked = actions_of(&policy, &knowledge, &[3, 4, 9, 11, 5, 6, 7, 2], &[4, 4]);
            assert_ne!(unmasked, padded, "fused = {fused}");
        }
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
