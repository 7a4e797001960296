//! The policy's transformer as OpenVLA's pretrained language model (`model.backbone = "openvla"`): the
//! policy's token sequence `[W_t, I, (state, wrist), T_var, T_act]` of width `dim` is projected to the LM's
//! width — except the instruction, whose tokens (the checkpoint's tokenizer) enter through the LM's own
//! token embedding — runs through every Llama layer (LoRA on its linear layers, pretrained tensors frozen) under the
//! CV-Atten layout of the sample's instruction length instead of the causal one, through the LM's final
//! norm, and is projected back to `dim` for the policy's heads — parallel decoding of the action chunk,
//! as with the from-scratch blocks.
//!
//! # Shapes
//! - `[B, S, dim]` → `[B, S, dim]`

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use deltavla_kernels::attention::{AttentionLayout, GroupMask};
use deltavla_models::Llama;

#[derive(Module, Debug)]
pub struct LmCore {
    lm: Llama,
    project_in: Linear,
    project_out: Linear,
    /// The CV-Atten layout of instruction length `l` at the LM's head width is `layouts[l - 1]`.
    #[module(skip)]
    layouts: Vec<AttentionLayout>,
}

impl LmCore {
    /// `layouts[l - 1]`: the group sizes and permission matrix of instruction length `l`.
    pub fn new(
        lm: Llama,
        dim: usize,
        layouts: Vec<(Vec<usize>, Vec<bool>)>,
        device: &Device,
    ) -> LmCore {
        let width = lm.hidden_size();
        let head_dim = lm.head_dim();
        let layouts = layouts
            .into_iter()
            .map(|(sizes, allowed)| {
                match GroupMask::from_sizes(&sizes, allowed)
                    .and_then(|mask| AttentionLayout::new(mask, head_dim))
                {
                    Ok(layout) => layout,
                    // The policy's layouts let every group see itself: never a row without a key.
                    Err(err) => panic!("the policy's LM layout is invalid: {err}"),
                }
            })
            .collect();
        LmCore {
            lm,
            project_in: LinearConfig::new(dim, width).init(device),
            project_out: LinearConfig::new(width, dim).init(device),
            layouts,
        }
    }

    /// The instruction's embedding rows (`[B, L]`, row `id + 1`, 0 = padding) as the LM's own token
    /// embeddings `[B, L, width]` (padding is embedded as token 0; the layout hides it).
    pub fn embed_instruction(&self, rows: Tensor<2, Int>) -> Tensor<3> {
        self.lm.embed(rows.sub_scalar(1).clamp_min(0))
    }

    /// The sequence of samples whose instruction has `real` tokens; the instruction's span of the
    /// projected sequence is replaced by its LM embeddings `instruction` (`[B, L, width]`).
    pub fn forward(
        &self,
        x: Tensor<3>,
        real: usize,
        span: std::ops::Range<usize>,
        instruction: Tensor<3>,
    ) -> Tensor<3> {
        let layout = &self.layouts[real.clamp(1, self.layouts.len()) - 1];
        let projected = self.project_in.forward(x);
        let s = projected.dims()[1];
        let mut parts = Vec::with_capacity(3);
        if span.start > 0 {
            parts.push(projected.clone().slice_dim(1, 0..span.start));
        }
        parts.push(instruction);
        if span.end < s {
            parts.push(projected.slice_dim(1, span.end..s));
        }
        let hidden = self
            .lm
            .hidden_states_with_layout(Tensor::cat(parts, 1), layout);
        self.project_out.forward(hidden)
    }
}
