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

/// Label noise on a map (Table VIII for depth and semantics): in each of the `rows` samples, each of the
/// `cells` cells (of `channels` values) is, with probability p, given the values of another cell of the
/// same sample drawn at random — the map keeps its values but they land in the wrong places. The draws
/// come from a stream of (seed, step, salt), so they are reproducible.
fn scramble_cells(
    values: &mut [f32],
    cells: usize,
    channels: usize,
    p: f32,
    seed: u64,
    step: usize,
    salt: u64,
) {
    if p <= 0.0 || cells < 2 {
        return;
    }
    let mut state = seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ salt;
    let mut next = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        state >> 33
    };
    let per_sample = cells * channels;
    for sample in values.chunks_exact_mut(per_sample) {
        let clean = sample.to_vec();
        for cell in 0..cells {
            let draw = next();
            let source = (next() % cells as u64) as usize;
            if ((draw & 0xFF_FFFF) as f32 / (1u64 << 24) as f32) < p {
                sample[cell * channels..(cell + 1) * channels]
                    .copy_from_slice(&clean[source * channels..(source + 1) * channels]);
            }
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
            wrist: false,
            future_labels: false,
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
        let (noise, seed) = (
            context.manifest.ablation.prior_noise,
            context.manifest.train.seed,
        );
        if let (true, Some(depth)) = (context.labels.depth, &batch.depth_t) {
            let mut depth = depth.clone();
            scramble_cells(&mut depth, maps.depth_cells, 1, noise, seed, step, 0xDE97);
            let target = matrix(depth, batch.size, maps.depth_cells, device);
            let l = mean_all((model.decode_depth(&knowledge) - target).powi_scalar(2));
            terms.insert("l_cur_depth".into(), json!(scalar(&l)?));
            parts.push(l.mul_scalar(weights.depth));
        }
        if let (true, Some(semantics)) = (context.labels.semantics, &batch.semantics_t) {
            let width = maps.semantic_cells * maps.semantic_channels;
            let mut semantics = semantics.clone();
            let (cells, channels) = (maps.semantic_cells, maps.semantic_channels);
            scramble_cells(&mut semantics, cells, channels, noise, seed, step, 0x5E3A);
            let target = matrix(semantics, batch.size, width, device);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_noise_moves_the_asked_fraction_of_cells_reproducibly() {
        // Two samples of 1,000 cells × 2 channels, every cell distinct.
        let clean: Vec<f32> = (0..2 * 1000 * 2).map(|i| i as f32).collect();
        let mut noisy = clean.clone();
        scramble_cells(&mut noisy, 1000, 2, 0.3, 7, 4, 1);
        let moved = (0..2000).filter(|&c| noisy[2 * c] != clean[2 * c]).count();
        // About 30 % drawn (a drawn cell can get itself back: 1 in 1,000).
        assert!((500..700).contains(&moved), "{moved} of 2000 cells moved");
        for c in 0..2000 {
            // A cell's channels move together, and only within its own sample.
            let value = noisy[2 * c];
            assert_eq!(noisy[2 * c + 1], value + 1.0);
            assert_eq!((value as usize) / 2000, c / 1000);
        }
        let mut again = clean.clone();
        scramble_cells(&mut again, 1000, 2, 0.3, 7, 4, 1);
        assert_eq!(again, noisy);
        let mut untouched = clean.clone();
        scramble_cells(&mut untouched, 1000, 2, 0.0, 7, 4, 1);
        assert_eq!(untouched, clean);
    }
}
