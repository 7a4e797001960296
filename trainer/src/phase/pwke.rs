//! Phase 1, PWKE: the semantic and geometry encoders learn world knowledge from the prior labels at t
//! (L_cur: MSE of the motion-mask, depth and semantic decoders, each where the shards have its column).

use burn::prelude::*;
use serde_json::{json, Map, Value};

use super::{scalar, Phase, PhaseKind};
use crate::context::{images, tokens, Context};
use crate::data::{Batch, Wanted};
use crate::error::{Result, TrainError};
use crate::model::pwke::Pwke;
use crate::reduce::mean_all;

pub(crate) struct PwkePhase;

/// Host-side corruption of prior labels (the paper's noise ablation): each cell flips with probability p,
/// drawn from a stream of (seed, step), so it is reproducible.
fn corrupt(mask: &mut [f32], p: f32, seed: u64, step: usize) {
    if p <= 0.0 {
        return;
    }
    let mut state = seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5DEE_CE66;
    for cell in mask {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        if ((state >> 40) as f32 / (1u64 << 24) as f32) < p {
            *cell = 1.0 - *cell;
        }
    }
}

/// `values` as a `[rows, width]` tensor on `device`.
fn matrix(values: Vec<f32>, rows: usize, width: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values, [rows, width]), device)
}

impl Phase for PwkePhase {
    type Model = Pwke;
    const KIND: PhaseKind = PhaseKind::Pwke;
    fn wanted(_context: &Context) -> Wanted {
        Wanted {
            labels: true,
            actions: false,
            state: false,
        }
    }

    fn prepare(_context: &Context) -> Result<Self> {
        Ok(PwkePhase)
    }

    fn build(&self, context: &Context) -> Pwke {
        context.new_pwke()
    }

    fn loss(
        &mut self,
        context: &Context,
        model: &Pwke,
        batch: &Batch,
        step: usize,
        terms: &mut Map<String, Value>,
    ) -> Result<Tensor<1>> {
        let device = &context.device;
        let size = context.manifest.data.image_size;
        let knowledge = model.forward(images(batch, false, size, device), tokens(batch, device));
        let mut parts: Vec<Tensor<1>> = Vec::new();
        let maps = context.maps;
        let weights = context.manifest.train.l_cur_weights;
        if context.labels.motion && maps.motion_cells > 0 {
            let mut target = batch.mask_t.clone().ok_or_else(|| {
                TrainError::Loader("a PWKE batch came without its motion masks".into())
            })?;
            let seed = context.manifest.train.seed;
            corrupt(
                &mut target,
                context.manifest.ablation.prior_noise,
                seed,
                step,
            );
            let target = matrix(target, batch.size, maps.motion_cells, device);
            let l = mean_all((model.decode_motion(&knowledge) - target).powi_scalar(2));
            terms.insert("l_cur_motion".into(), json!(scalar(&l)?));
            parts.push(l.mul_scalar(weights.motion));
        }
        if let (true, Some(depth)) = (context.labels.depth, &batch.depth_t) {
            let target = matrix(depth.clone(), batch.size, maps.depth_cells, device);
            let l = mean_all((model.decode_depth(&knowledge) - target).powi_scalar(2));
            terms.insert("l_cur_depth".into(), json!(scalar(&l)?));
            parts.push(l.mul_scalar(weights.depth));
        }
        if let (true, Some(semantics)) = (context.labels.semantics, &batch.semantics_t) {
            let width = maps.semantic_cells * maps.semantic_channels;
            let target = matrix(semantics.clone(), batch.size, width, device);
            let l = mean_all((model.decode_semantics(&knowledge) - target).powi_scalar(2));
            terms.insert("l_cur_semantics".into(), json!(scalar(&l)?));
            parts.push(l.mul_scalar(weights.semantics));
        }
        // No prior labels at all: keep the graph alive with a zero loss on the tokens.
        Ok(parts
            .into_iter()
            .reduce(|a, b| a + b)
            .unwrap_or_else(|| mean_all(knowledge.region.clone()).mul_scalar(0.0)))
    }
}
