//! The policy's transformer as OpenVLA's pretrained language model (`model.backbone = "openvla"`): the
//! policy's token sequence `[W_t, I, (state, wrist), T_var, T_act]` of width `dim` is projected to the LM's
//! width, runs through every Llama layer (LoRA on its linear layers, pretrained tensors frozen) under the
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

    /// The sequence of samples whose instruction has `real` tokens.
    pub fn forward(&self, x: Tensor<3>, real: usize) -> Tensor<3> {
        let layout = &self.layouts[real.clamp(1, self.layouts.len()) - 1];
        let hidden = self
            .lm
            .hidden_states_with_layout(self.project_in.forward(x), layout);
        self.project_out.forward(hidden)
    }
}
