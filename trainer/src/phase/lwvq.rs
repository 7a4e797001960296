//! Phase 2, LWVQ: with PWKE frozen, each modality's variation between W_t and W_{t+n} is encoded,
//! quantised against its codebook and decoded back to W_{t+n}; reconstruction + codebook + β · commitment.
//! After each step: the EMA codebook update (when on) and, every `codebook_reset_every` steps, dead codes
//! reset to the batch's worst-quantised rows.

use burn::prelude::*;
use serde_json::{json, Map, Value};

use super::{scalar, Phase, PhaseKind};
use crate::context::{detached, frozen_knowledge, Context};
use crate::data::{Batch, Wanted};
use crate::error::{Result, TrainError};
use crate::model::lwvq::{Lwvq, VqTerms};
use crate::model::pwke::Pwke;

pub(crate) struct LwvqPhase {
    pwke: Pwke,
    /// The last batch's VQ terms per unit (index, name), for the after-step updates.
    last: Vec<(usize, &'static str, VqTerms)>,
}

impl Phase for LwvqPhase {
    type Model = Lwvq;
    const KIND: PhaseKind = PhaseKind::Lwvq;
    fn wanted(_context: &Context) -> Wanted {
        Wanted {
            labels: false,
            actions: false,
            state: false,
            wrist: false,
            future_labels: false,
        }
    }

    fn prepare(context: &Context) -> Result<Self> {
        Ok(LwvqPhase {
            pwke: context.frozen(PhaseKind::Pwke, context.new_pwke())?,
            last: Vec::new(),
        })
    }

    fn build(&self, context: &Context) -> Lwvq {
        context.new_lwvq()
    }

    fn loss(
        &mut self,
        context: &Context,
        model: &Lwvq,
        batch: &Batch,
        _step: usize,
        terms: &mut Map<String, Value>,
    ) -> Result<Tensor<1>> {
        let (device, t) = (&context.device, &context.manifest.train);
        let (now, later) = frozen_knowledge(&self.pwke, batch, context);
        let (now, later) = (detached(&now, device), detached(&later, device));
        let mut total: Option<Tensor<1>> = None;
        self.last.clear();
        // Every unit's nearest codes in one dispatch (with the fused op).
        let all = model.all_terms(&now, &later)?;
        for ((i, name), vq) in model.units().into_iter().zip(all) {
            let commitment = vq.commitment.clone().mul_scalar(t.commitment_beta);
            // Under EMA the codebook follows its assignments instead of the codebook loss.
            let loss = if t.codebook_ema_decay.is_some() {
                vq.reconstruction.clone() + commitment
            } else {
                vq.reconstruction.clone() + vq.codebook.clone() + commitment
            };
            let usage = deltavla_kernels::vq::codebook_usage(&vq.indices, model.codebook_size());
            terms.insert(
                format!("{name}_reconstruction"),
                json!(scalar(&vq.reconstruction)?),
            );
            terms.insert(format!("{name}_codebook"), json!(scalar(&vq.codebook)?));
            terms.insert(
                format!("{name}_perplexity"),
                json!(deltavla_core::round6(usage.perplexity)),
            );
            terms.insert(format!("{name}_codes_used"), json!(usage.used));
            total = Some(match total {
                Some(sum) => sum + loss,
                None => loss,
            });
            self.last.push((i, name, vq));
        }
        total.ok_or_else(|| TrainError::Loader("LWVQ has no modality".into()))
    }

    fn after_step(
        &mut self,
        context: &Context,
        mut model: Lwvq,
        step: usize,
        terms: &mut Map<String, Value>,
    ) -> Result<Lwvq> {
        let t = &context.manifest.train;
        if let Some(decay) = t.codebook_ema_decay {
            for (i, _, vq) in &self.last {
                model = model.ema_update(*i, vq, decay, t.codebook_ema_eps)?;
            }
        }
        let every = t.codebook_reset_every;
        if every > 0 && (step + 1).is_multiple_of(every) {
            for (i, name, vq) in &self.last {
                let (next, reset) = model.reset_dead_codes(*i, vq)?;
                model = next;
                terms.insert(format!("{name}_codes_reset"), json!(reset.len()));
            }
        }
        Ok(model)
    }
}
