//! Autodiff for the fused attention: the forward runs the inner backend's op and saves q, k, v, out and the
//! row log-sum-exp (O(S·D) per head, never the S × S scores); the backward calls the inner backend's fused
//! backward, which recomputes the scores tile by tile.

use burn::backend::autodiff::{
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
    Autodiff,
};
use burn::backend::{tensor::FloatTensor, AutodiffBackend, Backend};

use super::fused_op::{AttentionLayout, FusedAttentionBackend};

#[derive(Debug)]
struct FusedAttentionBackward;

impl<B: Backend + FusedAttentionBackend> Backward<B, 3> for FusedAttentionBackward {
    /// q, k, v, out, lse and the layout.
    type State = (
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        AttentionLayout,
    );

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_q, node_k, node_v] = ops.parents;
        let dout = grads.consume::<B>(&ops.node);
        let (q, k, v, out, lse, layout) = ops.state;
        let (dq, dk, dv) = B::fused_masked_attention_backward(q, k, v, out, lse, dout, layout);
        for (node, grad) in [(node_q, dq), (node_k, dk), (node_v, dv)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

impl<B: Backend + FusedAttentionBackend, C: CheckpointStrategy> FusedAttentionBackend
    for Autodiff<B, C>
{
    fn fused_masked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> FloatTensor<Self> {
        match FusedAttentionBackward
            .prepare::<C>([q.node(), k.node(), v.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let (q, k, v) = (q.into_primitive(), k.into_primitive(), v.into_primitive());
                let (out, lse) = B::fused_masked_attention_forward(
                    q.clone(),
                    k.clone(),
                    v.clone(),
                    layout.clone(),
                );
                prep.finish((q, k, v, out.clone(), lse, layout), out)
            }
            OpsKind::UnTracked(prep) => {
                let (out, _) = B::fused_masked_attention_forward(
                    q.into_primitive(),
                    k.into_primitive(),
                    v.into_primitive(),
                    layout,
                );
                prep.finish(out)
            }
        }
    }

    /// Not differentiable itself (the backward building block): runs on the inner values, untracked.
    fn fused_masked_attention_forward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (out, lse) = B::fused_masked_attention_forward(
            q.into_primitive(),
            k.into_primitive(),
            v.into_primitive(),
            layout,
        );
        (Self::from_inner(out), Self::from_inner(lse))
    }

    fn fused_masked_attention_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        out: FloatTensor<Self>,
        lse: FloatTensor<Self>,
        dout: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (dq, dk, dv) = B::fused_masked_attention_backward(
            q.into_primitive(),
            k.into_primitive(),
            v.into_primitive(),
            out.into_primitive(),
            lse.into_primitive(),
            dout.into_primitive(),
            layout,
        );
        (
            Self::from_inner(dq),
            Self::from_inner(dk),
            Self::from_inner(dv),
        )
    }
}
