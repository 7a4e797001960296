//! Phase 3, the policy: with PWKE and LWVQ frozen, the CV-Atten transformer predicts the action chunk and
//! the variation tokens; L1 on the actions + λ_var · MSE to the variation targets (the frozen LWVQ's
//! quantised variation, or the continuous alternative of `ablation.variation`). Table IX's "future"
//! decodes the variation tokens to the label maps at t+n instead (motion from the region group, depth and
//! semantics from theirs) and regresses them with MSE.

use burn::prelude::*;
use serde_json::{json, Map, Value};

use super::{scalar, Phase, PhaseKind};
use crate::context::{detached, extras, frozen_knowledge, instruction_lengths, tokens, Context};
use crate::data::{Batch, Wanted};
use crate::error::{Result, TrainError};
use crate::manifest::{AblationConfig, VariationKind};
use crate::model::lwvq::modality_present;
use crate::model::lwvq::Lwvq;
use crate::model::policy::Policy;
use crate::model::pwke::{Pwke, WorldKnowledge};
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
        VariationKind::Future => {
            unreachable!("the future variation regresses labels (future_loss), not LWVQ targets")
        }
    };
    Ok(Tensor::cat(parts, 1))
}

/// Table IX "future": MSE of the label maps at t+n decoded from the variation tokens, averaged over the
/// labels the shards have (each term is also logged).
fn future_loss(
    model: &Policy,
    variation: &Tensor<3>,
    batch: &Batch,
    device: &Device,
    terms: &mut Map<String, Value>,
) -> Result<Tensor<1>> {
    let predicted = model.future_labels(variation);
    let mut parts = Vec::new();
    for (name, prediction, target) in [
        ("motion", predicted.motion, &batch.mask_tn),
        ("depth", predicted.depth, &batch.depth_tn),
        ("semantics", predicted.semantics, &batch.semantics_tn),
    ] {
        let Some(prediction) = prediction else {
            continue;
        };
        let target = target.as_ref().ok_or_else(|| {
            TrainError::Loader(format!(
                "a policy batch came without the {name} labels at t+n"
            ))
        })?;
        let [b, width] = prediction.dims();
        let target = Tensor::<2>::from_data(TensorData::new(target.clone(), [b, width]), device);
        let l = mean_all((prediction - target).powi_scalar(2));
        terms.insert(format!("l_var_{name}"), json!(scalar(&l)?));
        parts.push(l);
    }
    let count = parts.len();
    parts
        .into_iter()
        .reduce(|a, b| a + b)
        .map(|sum| sum.div_scalar(count as f64))
        .ok_or_else(|| TrainError::Loader("the future variation has no label to regress".into()))
}

impl Phase for PolicyPhase {
    type Model = Policy;
    const KIND: PhaseKind = PhaseKind::Policy;
    fn wanted(context: &Context) -> Wanted {
        // Table IX's "future" regresses the labels at t+n.
        let future = context.manifest.ablation.variation == VariationKind::Future;
        Wanted {
            labels: future,
            actions: true,
            state: context.manifest.model.proprioception,
            wrist: context.manifest.model.wrist_camera,
            future_labels: future,
        }
    }

    fn prepare(context: &Context) -> Result<Self> {
        let labels = &context.labels;
        if context.manifest.ablation.variation == VariationKind::Future
            && context.manifest.ablation.lwvq
            && !(labels.motion || labels.depth || labels.semantics)
        {
            return Err(TrainError::shards(
                &context.manifest.data.shards[0],
                "ablation.variation = \"future\" regresses the label maps at t+n, and the shards have no label columns",
            ));
        }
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

    fn after_checkpoint(
        &mut self,
        context: &Context,
        model: &Policy,
        step: usize,
        dir: &std::path::Path,
    ) -> Result<()> {
        match context.manifest.eval.closed_loop_every {
            Some(every) if step.is_multiple_of(every) => {
                crate::closed_loop::evaluate_step(context, &self.pwke, &model.valid(), step, dir)
                    .map(|_| ())
            }
            _ => Ok(()),
        }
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
            &instruction_lengths(batch),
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
        let l_var = if m.ablation.variation == VariationKind::Future {
            future_loss(model, &variation, batch, device, terms)?
        } else {
            let targets = variation_targets(lwvq, &now, &later, &m.ablation)?;
            mean_all((variation - targets).powi_scalar(2))
        };
        terms.insert("l_var".into(), json!(scalar(&l_var)?));
        Ok(l_act + l_var.mul_scalar(f64::from(m.train.lambda_var)))
    }
}
