//! Phase 3, the policy: with PWKE and LWVQ frozen, the CV-Atten transformer predicts the action chunk and
//! the variation tokens; L1 on the actions + λ_var · MSE to the variation targets (the frozen LWVQ's
//! quantised variation, or the continuous / future alternatives of `ablation.variation`).

use burn::prelude::*;
use serde_json::{json, Map, Value};

use super::{scalar, Phase, PhaseKind};
use crate::context::{detached, extras, frozen_knowledge, tokens, Context};
use crate::data::{Batch, Wanted};
use crate::error::Result;
use crate::manifest::{AblationConfig, VariationKind};
use crate::model::lwvq::Lwvq;
use crate::model::policy::Policy;
use crate::model::pwke::{Pwke, WorldKnowledge};
use crate::phase::lwvq::modality_present;
use crate::reduce::mean_all;

pub(crate) struct PolicyPhase {
    pwke: Pwke,
    /// None with LWVQ ablated (no variation tokens, no L_var).
    lwvq: Option<Lwvq>,
}

/// The policy's variation targets `[B, G·V, C']` in its order (semantic, depth, region), for the
/// modalities whose cues are on.
fn variation_targets(
    lwvq: &Lwvq,
    now: &WorldKnowledge,
    later: &WorldKnowledge,
    ablation: &AblationConfig,
    tokens: usize,
) -> Result<Tensor<3>> {
    let kind = ablation.variation;
    // Shared (Table IX): one unit over all present modalities; separated: the present modalities in
    // the policy's order (semantic, depth, region).
    let order: Vec<usize> = if lwvq.is_shared() {
        vec![0]
    } else {
        [1usize, 2, 0]
            .into_iter()
            .filter(|&m| modality_present(m, ablation))
            .collect()
    };
    let parts: Vec<Tensor<3>> = match kind {
        VariationKind::Latent => {
            let units = lwvq.units();
            let all = lwvq.targets(now, later)?;
            order
                .iter()
                .filter_map(|&m| {
                    units
                        .iter()
                        .position(|(u, _)| *u == m)
                        .map(|i| all[i].clone())
                })
                .collect()
        }
        VariationKind::Continuous => order
            .iter()
            .map(|&m| lwvq.encode(m, now, later).detach())
            .collect(),
        VariationKind::Future => order
            .iter()
            .map(|&m| {
                let future = lwvq.sequence(m, later);
                let [b, _, d] = future.dims();
                future.mean_dim(1).expand([b, tokens, d])
            })
            .collect(),
    };
    Ok(Tensor::cat(parts, 1))
}

impl Phase for PolicyPhase {
    type Model = Policy;
    const KIND: PhaseKind = PhaseKind::Policy;
    fn wanted(context: &Context) -> Wanted {
        Wanted {
            labels: false,
            actions: true,
            state: context.manifest.model.proprioception,
            wrist: context.manifest.model.wrist_camera,
        }
    }

    fn prepare(context: &Context) -> Result<Self> {
        Ok(PolicyPhase {
            pwke: context.frozen(PhaseKind::Pwke, context.new_pwke())?,
            lwvq: if context.manifest.ablation.lwvq {
                Some(context.frozen(PhaseKind::Lwvq, context.new_lwvq())?)
            } else {
                None
            },
        })
    }

    fn build(&self, context: &Context) -> Policy {
        context.new_policy()
    }

    fn loss(
        &mut self,
        context: &Context,
        model: &Policy,
        batch: &Batch,
        _step: usize,
        terms: &mut Map<String, Value>,
    ) -> Result<Tensor<1>> {
        let (device, m) = (&context.device, &context.manifest);
        let (now, later) = frozen_knowledge(&self.pwke, batch, context);
        let (actions, variation) = model.forward(
            &detached(&now, device),
            tokens(batch, device),
            extras(batch, context, device),
        );
        let target_actions = Tensor::<3>::from_data(
            TensorData::new(
                batch.actions.clone(),
                [batch.size, m.data.chunk, context.action_dim],
            ),
            device,
        );
        let l_act = mean_all((actions - target_actions).abs());
        terms.insert("l_act".into(), json!(scalar(&l_act)?));
        let (Some(lwvq), Some(variation)) = (&self.lwvq, variation) else {
            return Ok(l_act);
        };
        let targets = variation_targets(lwvq, &now, &later, &m.ablation, m.model.variation_tokens)?;
        let l_var = mean_all((variation - Tensor::from_inner(targets)).powi_scalar(2));
        terms.insert("l_var".into(), json!(scalar(&l_var)?));
        Ok(l_act + l_var.mul_scalar(f64::from(m.train.lambda_var)))
    }
}
