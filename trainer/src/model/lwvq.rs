//! LWVQ over token sequences: per modality (region, semantic, depth) an encoder reads the token sequences
//! of W_t and W_{t+n} (each token plus a learned time embedding) together with `variation_tokens` latent
//! queries, and the queries' outputs, projected to the codebook's width, are the continuous variation;
//! it is quantised with that modality's codebook (size × dim from the manifest). A decoder reads W_t's
//! tokens, the quantised variation (projected back to the model width) and one learned query per token of
//! W_{t+n}, and reconstructs W_{t+n}'s token sequence. Both are small spatio-temporal transformers with
//! full attention (`model.lwvq_layers` layers each) — our choice in place of the C-ViViT the paper uses,
//! whose factorised space/time attention has nothing to factorise over two time steps. VQ-VAE objective:
//! reconstruction (MSE over every token) + codebook + β · commitment, straight-through gradients. With
//! `separated_variation = false` all modalities share one codebook.
//!
//! # Shapes
//! - world knowledge per modality `[B, T, D]` at t and t+n; variation `[B, V, C]`

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;

use super::block::{AttentionMask, ExpertBlock};
use super::pwke::WorldKnowledge;
use crate::error::{Result, TrainError};
use crate::host::{host_f32, host_indices};
use crate::manifest::{AblationConfig, ModelConfig};
use crate::reduce::mean_all;
use deltavla_kernels::vq::vector_quantize;

pub const MODALITIES: [&str; 3] = ["region", "semantic", "depth"];

/// A stack of full-attention blocks over one sequence layout, with a final norm.
#[derive(Module, Debug)]
struct SequenceTransformer {
    blocks: Vec<ExpertBlock>,
    norm: LayerNorm,
    #[module(skip)]
    mask: AttentionMask,
}

impl SequenceTransformer {
    fn new(model: &ModelConfig, seq: usize, device: &Device) -> Self {
        SequenceTransformer {
            blocks: (0..model.lwvq_layers.max(1))
                .map(|_| ExpertBlock::new(model.dim, model.heads, 1, device))
                .collect(),
            norm: LayerNormConfig::new(model.dim).init(device),
            mask: AttentionMask::new(
                &[seq],
                vec![true],
                model.dim / model.heads.max(1),
                model.fused_kernels,
            ),
        }
    }

    fn forward(&self, mut x: Tensor<3>) -> Tensor<3> {
        let device = x.device();
        let mask = self.mask.prepare(&device);
        let everyone = Tensor::<3>::ones([1, self.mask.seq(), 1], &device);
        for block in &self.blocks {
            x = block.forward(x, &mask, std::slice::from_ref(&everyone), None);
        }
        self.norm.forward(x)
    }
}

fn learned(shape: [usize; 2], device: &Device) -> Param<Tensor<2>> {
    Param::from_tensor(Tensor::random(
        shape,
        burn::tensor::Distribution::Normal(0.0, 0.02),
        device,
    ))
}

/// `[n, D]` parameters broadcast over the batch: `[B, n, D]`.
fn batched(param: &Param<Tensor<2>>, b: usize) -> Tensor<3> {
    let [n, d] = param.val().dims();
    param.val().unsqueeze::<3>().expand([b, n, d])
}

#[derive(Module, Debug)]
pub struct ModalityVq {
    /// Time embeddings of the t and t+n frames `[2, D]`.
    time: Param<Tensor<2>>,
    /// The encoder's variation queries `[V, D]` and the decoder's per-token queries `[T, D]`.
    latent_queries: Param<Tensor<2>>,
    token_queries: Param<Tensor<2>>,
    encoder: SequenceTransformer,
    to_code: Linear,
    from_code: Linear,
    decoder: SequenceTransformer,
    tokens: usize,
    code_dim: usize,
    knowledge_tokens: usize,
}

impl ModalityVq {
    fn new(model: &ModelConfig, knowledge_tokens: usize, device: &Device) -> Self {
        let (v, c, d, t) = (
            model.variation_tokens,
            model.codebook_dim,
            model.dim,
            knowledge_tokens,
        );
        ModalityVq {
            time: learned([2, d], device),
            latent_queries: learned([v, d], device),
            token_queries: learned([t, d], device),
            encoder: SequenceTransformer::new(model, 2 * t + v, device),
            to_code: LinearConfig::new(d, c).init(device),
            from_code: LinearConfig::new(c, d).init(device),
            decoder: SequenceTransformer::new(model, t + v + t, device),
            tokens: v,
            code_dim: c,
            knowledge_tokens: t,
        }
    }

    /// The tokens of one frame with its time embedding.
    fn timed(&self, tokens: &Tensor<3>, step: usize) -> Tensor<3> {
        let [_, _, d] = tokens.dims();
        let time = self
            .time
            .val()
            .slice_dim(0, step..step + 1)
            .reshape([1, 1, d]);
        tokens.clone() + time
    }

    /// `[B, T, D]` at t and t+n → the continuous variation `[B, V, C]`.
    fn encode(&self, now: &Tensor<3>, later: &Tensor<3>) -> Tensor<3> {
        let [b, t, _] = now.dims();
        let x = Tensor::cat(
            vec![
                self.timed(now, 0),
                self.timed(later, 1),
                batched(&self.latent_queries, b),
            ],
            1,
        );
        let out = self.encoder.forward(x);
        self.to_code
            .forward(out.slice_dim(1, 2 * t..2 * t + self.tokens))
    }

    /// W_t's tokens and the quantised variation `[B, V, C]` → W_{t+n}'s tokens `[B, T, D]`.
    fn decode(&self, now: &Tensor<3>, variation: Tensor<3>) -> Tensor<3> {
        let [b, t, _] = now.dims();
        let x = Tensor::cat(
            vec![
                self.timed(now, 0),
                self.from_code.forward(variation),
                batched(&self.token_queries, b),
            ],
            1,
        );
        let out = self.decoder.forward(x);
        let start = t + self.tokens;
        out.slice_dim(1, start..start + self.knowledge_tokens)
    }
}

/// Per modality: reconstruction, codebook and commitment losses, and the code indices `[B·V]`.
pub struct VqTerms {
    pub reconstruction: Tensor<1>,
    pub codebook: Tensor<1>,
    pub commitment: Tensor<1>,
    pub indices: Vec<u32>,
    /// On the host, for the dead-code reset: the encoder outputs `[B·V × C]` and each row's squared
    /// quantisation error.
    pub z: Vec<f32>,
    pub squared_error: Vec<f32>,
}

/// What quantising a batch gives.
struct Quantized {
    straight_through: Tensor<3>,
    indices: Vec<u32>,
    codebook_loss: Tensor<1>,
    commitment: Tensor<1>,
    z: Vec<f32>,
    squared_error: Vec<f32>,
}

#[derive(Module, Debug)]
pub struct Lwvq {
    modalities: Vec<ModalityVq>,
    codebooks: Vec<Param<Tensor<2>>>,
    /// EMA statistics per codebook (cluster sizes `[K]`, running sums `[K, C]`), used only with
    /// `train.codebook_ema_decay`; parameters so checkpoints carry them, but never given gradients.
    ema_cluster_size: Vec<Param<Tensor<1>>>,
    ema_embed_sum: Vec<Param<Tensor<2>>>,
    shared: bool,
    /// The modalities that take part (Table VI removes a cue), in MODALITIES order.
    #[module(skip)]
    present: Vec<usize>,
    /// The fused nearest-code op (`deltavla_kernels::vq`) instead of the plain Burn distance matrix.
    fused: bool,
}

/// The parameter with new host values (same id, device and gradient tracking).
fn replace_values<const D: usize>(
    param: Param<Tensor<D>>,
    values: Vec<f32>,
    shape: [usize; D],
) -> Param<Tensor<D>> {
    param.map(|old| {
        let device = old.device();
        let fresh = Tensor::<D>::from_data(TensorData::new(values, shape), &device);
        if device.is_autodiff() {
            fresh.require_grad()
        } else {
            fresh
        }
    })
}

/// Replaces `params[i]`'s values in place (see [`replace_values`]).
fn replace_at<const D: usize>(
    params: &mut Vec<Param<Tensor<D>>>,
    i: usize,
    values: Vec<f32>,
    shape: [usize; D],
) {
    let old = params.remove(i);
    params.insert(i, replace_values(old, values, shape));
}

/// Whether modality `m` (MODALITIES order) takes part: Table VI's cue switches remove the semantic or
/// depth world knowledge from LWVQ and the policy.
pub fn modality_present(m: usize, ablation: &AblationConfig) -> bool {
    match MODALITIES[m] {
        "semantic" => ablation.semantic_cues,
        "depth" => ablation.depth_cues,
        _ => true,
    }
}

impl Lwvq {
    pub fn new(model: &ModelConfig, ablation: &AblationConfig, device: &Device) -> Self {
        let c = model.codebook_dim;
        let books = if ablation.separated_variation {
            MODALITIES.len()
        } else {
            1
        };
        let initial: Vec<Tensor<2>> = (0..books)
            .map(|_| {
                Tensor::random(
                    [model.codebook_size, c],
                    burn::tensor::Distribution::Normal(0.0, 1.0),
                    device,
                )
            })
            .collect();
        let codebooks = initial.iter().cloned().map(Param::from_tensor).collect();
        let present: Vec<usize> = (0..MODALITIES.len())
            .filter(|&m| modality_present(m, ablation))
            .collect();
        // In MODALITIES order: region tokens, then the semantic and depth world tokens.
        let tokens = [model.region_tokens, model.world_tokens, model.world_tokens];
        // Separated: one unit per present modality (a removed cue gets no modules at all).
        let modalities = if ablation.separated_variation {
            present
                .iter()
                .map(|&m| ModalityVq::new(model, tokens[m], device))
                .collect()
        } else {
            // Shared (Table IX): one encoder over every present modality's tokens, one set of V latents.
            let joint = present.iter().map(|&m| tokens[m]).sum();
            vec![ModalityVq::new(model, joint, device)]
        };
        Lwvq {
            modalities,
            present,
            codebooks,
            // Cluster sizes start at one and sums at the codes themselves, so an unused code stays where
            // it is under EMA (sum / size) instead of blowing up as its size decays towards zero.
            ema_cluster_size: (0..books)
                .map(|_| Param::from_tensor(Tensor::ones([model.codebook_size], device)))
                .collect(),
            ema_embed_sum: initial.into_iter().map(Param::from_tensor).collect(),
            shared: !ablation.separated_variation,
            fused: model.fused_kernels,
        }
    }

    pub fn codebook_size(&self) -> usize {
        self.codebooks[0].val().dims()[0]
    }

    /// What LWVQ quantises, as (index for `terms` / `encode`, name in the metrics): each present
    /// modality, or one "shared" unit over all of them.
    pub fn units(&self) -> Vec<(usize, &'static str)> {
        if self.shared {
            vec![(0, "shared")]
        } else {
            self.present.iter().map(|&m| (m, MODALITIES[m])).collect()
        }
    }

    pub fn is_shared(&self) -> bool {
        self.shared
    }

    /// The encoder/decoder of unit `m` (a modality index, or 0 when shared).
    fn unit(&self, m: usize) -> &ModalityVq {
        let position = if self.shared {
            Some(0)
        } else {
            self.present.iter().position(|&p| p == m)
        };
        match position.and_then(|i| self.modalities.get(i)) {
            Some(unit) => unit,
            // Units come from `units()`, which lists only the present modalities.
            None => unreachable!("LWVQ has no unit for modality {m} (its cue is removed)"),
        }
    }

    /// The token sequence unit `m` reads: its modality's tokens, or (shared) all present modalities'.
    pub fn sequence(&self, m: usize, knowledge: &WorldKnowledge) -> Tensor<3> {
        if self.shared {
            let parts = Self::parts(knowledge);
            Tensor::cat(self.present.iter().map(|&p| parts[p].clone()).collect(), 1)
        } else {
            Self::parts(knowledge)[m].clone()
        }
    }

    fn parts(knowledge: &WorldKnowledge) -> [&Tensor<3>; 3] {
        [&knowledge.region, &knowledge.semantic, &knowledge.depth]
    }

    /// The continuous (pre-quantisation) variation of modality m: `[B, V, C]`.
    pub fn encode(&self, m: usize, now: &WorldKnowledge, later: &WorldKnowledge) -> Tensor<3> {
        self.unit(m)
            .encode(&self.sequence(m, now), &self.sequence(m, later))
    }

    /// Nearest code per row (squared L2, lowest index on ties) and the quantised rows.
    fn quantize(&self, m: usize, z: Tensor<3>) -> Result<Quantized> {
        let [b, v, c] = z.dims();
        let codebook = self.codebooks[if self.shared { 0 } else { m }].val();
        let flat = z.clone().reshape([b * v, c]);
        if self.fused {
            return Self::quantize_fused(flat, codebook, [b, v, c]);
        }
        let distances = flat.clone().powi_scalar(2).sum_dim(1)
            - flat
                .clone()
                .matmul(codebook.clone().transpose())
                .mul_scalar(2.0)
            + codebook.clone().powi_scalar(2).sum_dim(1).transpose();
        let indices_tensor = distances.detach().argmin(1).reshape([b * v]);
        let indices = host_indices(indices_tensor.clone(), "the VQ code indices")?;
        let q = codebook.select(0, indices_tensor).reshape([b, v, c]);
        let codebook_loss = mean_all((z.clone().detach() - q.clone()).powi_scalar(2));
        let commitment = mean_all((z.clone() - q.clone().detach()).powi_scalar(2));
        let errors = (flat.clone() - q.clone().reshape([b * v, c]))
            .detach()
            .powi_scalar(2)
            .sum_dim(1)
            .reshape([b * v]);
        let straight_through = z.clone() + (q - z).detach();
        Ok(Quantized {
            straight_through,
            indices,
            codebook_loss,
            commitment,
            z: host_f32(flat.detach(), "the VQ encoder outputs")?,
            squared_error: host_f32(errors, "the VQ errors")?,
        })
    }

    fn quantize_fused(
        flat: Tensor<2>,
        codebook: Tensor<2>,
        [b, v, c]: [usize; 3],
    ) -> Result<Quantized> {
        // Shapes come from the model config (code_dim ≤ 128 is checked by the manifest).
        let vq = vector_quantize(flat.clone(), codebook)
            .map_err(|e| TrainError::Device(format!("fused VQ: {e}")))?;
        Self::quantized_from(vq, flat, [b, v, c])
    }

    /// Nearest codes of every unit's `z` (in `units` order). With the fused op and several units, one
    /// dispatch finds all of them (each unit against its own codebook); each unit gets what
    /// [`Lwvq::quantize`] gives it alone.
    fn quantize_all(&self, units: &[(usize, &str)], zs: Vec<Tensor<3>>) -> Result<Vec<Quantized>> {
        let one_shape = zs.windows(2).all(|pair| pair[0].dims() == pair[1].dims());
        if !self.fused || self.shared || zs.len() < 2 || !one_shape {
            return units
                .iter()
                .zip(zs)
                .map(|(&(m, _), z)| self.quantize(m, z))
                .collect();
        }
        let [b, v, c] = zs[0].dims();
        let flats: Vec<Tensor<2>> = zs.iter().map(|z| z.clone().reshape([b * v, c])).collect();
        let pairs = units
            .iter()
            .zip(&flats)
            .map(|(&(m, _), flat)| (flat.clone(), self.codebooks[m].val()))
            .collect();
        let vqs = deltavla_kernels::vq::vector_quantize_grouped(pairs)
            .map_err(|e| TrainError::Device(format!("fused VQ: {e}")))?;
        vqs.into_iter()
            .zip(flats)
            .map(|(vq, flat)| Self::quantized_from(vq, flat, [b, v, c]))
            .collect()
    }

    /// What the trainer keeps of one fused quantisation of `flat` (`[b·v, c]`).
    fn quantized_from(
        vq: deltavla_kernels::vq::VectorQuantized,
        flat: Tensor<2>,
        [b, v, c]: [usize; 3],
    ) -> Result<Quantized> {
        Ok(Quantized {
            straight_through: vq.straight_through.reshape([b, v, c]),
            indices: host_indices(vq.indices, "the VQ code indices")?,
            codebook_loss: vq.codebook_loss,
            commitment: vq.commitment_loss,
            z: host_f32(flat.detach(), "the VQ encoder outputs")?,
            squared_error: host_f32(vq.squared_error, "the VQ errors")?,
        })
    }

    /// Codebook `book`'s EMA statistics on the host.
    fn ema_state(&self, book: usize) -> Result<deltavla_kernels::vq::EmaState> {
        Ok(deltavla_kernels::vq::EmaState {
            cluster_size: host_f32(self.ema_cluster_size[book].val(), "the EMA code sizes")?,
            embed_avg: host_f32(self.ema_embed_sum[book].val(), "the EMA code sums")?,
        })
    }

    /// Stores new host values of codebook `book` and its EMA statistics.
    fn store_book(
        &mut self,
        book: usize,
        codebook: Vec<f32>,
        state: deltavla_kernels::vq::EmaState,
        [k, c]: [usize; 2],
    ) {
        replace_at(&mut self.codebooks, book, codebook, [k, c]);
        replace_at(&mut self.ema_cluster_size, book, state.cluster_size, [k]);
        replace_at(&mut self.ema_embed_sum, book, state.embed_avg, [k, c]);
    }

    /// One EMA codebook step from modality `m`'s batch (`kernels::vq::ema_update`: decay, Laplace
    /// smoothing `eps`); the codebook then follows the running means of its assigned encoder outputs.
    pub fn ema_update(mut self, m: usize, terms: &VqTerms, decay: f64, eps: f64) -> Result<Lwvq> {
        let book = if self.shared { 0 } else { m };
        let [k, c] = self.codebooks[book].val().dims();
        let mut state = self.ema_state(book)?;
        let (_, _, codebook) = deltavla_kernels::vq::ema_update(
            &mut state,
            &terms.z,
            &terms.indices,
            c,
            decay as f32,
            eps as f32,
        );
        self.store_book(book, codebook, state, [k, c]);
        Ok(self)
    }

    /// Replaces the codes of modality `m`'s codebook that no row of `terms` chose by its worst-quantised
    /// rows (deterministic; `kernels::vq::reset_dead_codes`). Returns the model and the codes reset.
    pub fn reset_dead_codes(mut self, m: usize, terms: &VqTerms) -> Result<(Lwvq, Vec<usize>)> {
        let book = if self.shared { 0 } else { m };
        let codebook = self.codebooks[book].val();
        let [k, c] = codebook.dims();
        let usage = deltavla_kernels::vq::codebook_usage(&terms.indices, k);
        if usage.used == k {
            return Ok((self, Vec::new()));
        }
        let mut values = host_f32(codebook, "the codebook")?;
        let reset = deltavla_kernels::vq::reset_dead_codes(
            &mut values,
            &usage.counts,
            &terms.z,
            &terms.squared_error,
            c,
            1,
        );
        if reset.is_empty() {
            return Ok((self, reset));
        }
        // A reset code restarts its EMA statistics too (size 1, sum = its new value), so an EMA step does
        // not pull it back to where it died.
        let mut state = self.ema_state(book)?;
        for &code in &reset {
            state.cluster_size[code] = 1.0;
            state.embed_avg[code * c..(code + 1) * c]
                .copy_from_slice(&values[code * c..(code + 1) * c]);
        }
        self.store_book(book, values, state, [k, c]);
        Ok((self, reset))
    }

    /// Every unit's losses for a batch, in [`Lwvq::units`] order, the nearest codes of all units found
    /// together (see [`Lwvq::quantize_all`]).
    pub fn all_terms(&self, now: &WorldKnowledge, later: &WorldKnowledge) -> Result<Vec<VqTerms>> {
        let units = self.units();
        let zs = units
            .iter()
            .map(|&(m, _)| self.encode(m, now, later))
            .collect();
        let quantized = self.quantize_all(&units, zs)?;
        units
            .iter()
            .zip(quantized)
            .map(|(&(m, _), q)| self.terms_from(m, now, later, q))
            .collect()
    }

    /// Unit m's losses from its quantisation.
    fn terms_from(
        &self,
        m: usize,
        now: &WorldKnowledge,
        later: &WorldKnowledge,
        quantized: Quantized,
    ) -> Result<VqTerms> {
        let Quantized {
            straight_through: quantized,
            indices,
            codebook_loss: codebook,
            commitment,
            z,
            squared_error,
        } = quantized;
        let predicted = self.unit(m).decode(&self.sequence(m, now), quantized);
        let target = self.sequence(m, later);
        Ok(VqTerms {
            reconstruction: mean_all((predicted - target).powi_scalar(2)),
            codebook,
            commitment,
            indices,
            z,
            squared_error,
        })
    }

    /// The quantised variation targets for the policy (no gradient): `[B, V, C]` per unit (see
    /// [`Lwvq::units`]).
    pub fn targets(&self, now: &WorldKnowledge, later: &WorldKnowledge) -> Result<Vec<Tensor<3>>> {
        let units = self.units();
        let zs = units
            .iter()
            .map(|&(m, _)| self.encode(m, now, later))
            .collect();
        Ok(self
            .quantize_all(&units, zs)?
            .into_iter()
            .map(|q| q.straight_through.detach())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn knowledge(model: &ModelConfig, seed: u64, device: &Device) -> WorldKnowledge {
        device.seed(seed);
        let tokens = |n: usize| {
            Tensor::<3>::random(
                [2, n, model.dim],
                burn::tensor::Distribution::Default,
                device,
            )
        };
        WorldKnowledge {
            region: tokens(model.region_tokens),
            semantic: tokens(model.world_tokens),
            depth: tokens(model.world_tokens),
        }
    }

    #[test]
    fn the_variation_comes_from_both_frames_and_the_decoder_rebuilds_every_token() {
        let device = Device::flex();
        let model = ModelConfig {
            dim: 16,
            heads: 2,
            region_tokens: 5,
            world_tokens: 3,
            variation_tokens: 2,
            codebook_dim: 4,
            fused_kernels: false,
            ..ModelConfig::default()
        };
        let lwvq = Lwvq::new(&model, &AblationConfig::default(), &device);
        let (now, later, other) = (
            knowledge(&model, 1, &device),
            knowledge(&model, 2, &device),
            knowledge(&model, 3, &device),
        );
        let z = lwvq.encode(0, &now, &later);
        assert_eq!(z.dims(), [2, 2, 4]);
        let changed = lwvq.encode(0, &now, &other);
        let differs = (z - changed).abs().sum().try_into_vec_as::<f32>().unwrap()[0];
        assert!(differs > 0.0, "the variation must depend on W_{{t+n}}");
        let rebuilt = lwvq.modalities[0].decode(&now.region, lwvq.encode(0, &now, &later));
        assert_eq!(
            rebuilt.dims(),
            [2, 5, 16],
            "one output per token of W_{{t+n}}"
        );
        // Unit 1 is the semantic modality (units in MODALITIES order, all present).
        assert_eq!(lwvq.units()[1], (1, "semantic"));
        let terms = lwvq.all_terms(&now, &later).unwrap().remove(1);
        assert!(scalar_of(&terms.reconstruction).is_finite());
        assert_eq!(terms.indices.len(), 2 * 2);
    }

    fn scalar_of(t: &Tensor<1>) -> f32 {
        t.clone().try_into_vec_as::<f32>().unwrap()[0]
    }
}
