//! CoTracker3 (the reference's `CoTrackerThreeOffline`): point tracks through a video from query points
//! `(t, x, y)`, with visibility and confidence, by iterative refinement of correlation features.
//!
//! Per frame, the feature encoder ([`CotrackerEncoder`]) gives a map at `1/stride` resolution, L2-normalised
//! per pixel and average-pooled into `corr_levels` levels. Each query samples a `(2r+1)²` support patch of
//! features at its own frame; every refinement iteration samples the same patch around the current estimate
//! in every frame, correlates the two patches (`(2r+1)⁴` values per level), embeds them with an MLP, adds the
//! current visibility and confidence, a sin/cos encoding of the motion to the neighbouring frames and the
//! time embedding, and lets the update transformer ([`UpdateFormer`]) predict the change.
//!
//! Sampling is bilinear with align_corners=True and border padding, as the reference's `bilinear_sampler`
//! (`grid_sample`); the first axis of a support patch is the x offset, the second the y offset.
//! The per-iteration sampling and correlation is the kernel crate's correlation op (a WGSL kernel on wgpu
//! that never holds the sampled patches, plain Burn on Flex).
//!
//! # Shapes
//! - video `[B, T, 3, H, W]`, values 0..255 (H and W multiples of the stride); queries `[B, N, 3]`
//!   `(t, x, y)` in pixels → tracks `[B, T, N, 2]` (x, y), visibility and confidence `[B, T, N]` in (0, 1).

use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use deltavla_core::taps::pytorch_linear;
use deltavla_kernels::activation::gelu;
use deltavla_kernels::axis_taps::apply_axis_taps;

use crate::cotracker_encoder::{CotrackerEncoder, CotrackerEncoderConfig};
use deltavla_kernels::correlation::{correlation_volume, MAX_RADIUS};

use crate::cotracker_sampling::{
    average_pool2, motion_encoding, normalise_channels, patch_points, sample_border, POSENC_DEGREES,
};
use crate::cotracker_update::{UpdateFormer, UpdateFormerConfig};
use crate::layers::Linear;
use crate::weights::{Checkpoint, WeightError, WeightSource};

/// CoTracker3's sizes: every number the reference hard-codes is a field (the fixtures use reduced ones).
#[derive(Debug, Clone, PartialEq)]
pub struct Cotracker3Config {
    pub encoder: CotrackerEncoderConfig,
    pub update: UpdateFormerConfig,
    /// Frames of the time embedding (the model's window).
    pub window_len: usize,
    /// r: support patches are `(2r + 1)²`.
    pub corr_radius: usize,
    pub corr_levels: usize,
    pub corr_hidden: usize,
    pub corr_out: usize,
    /// `(height, width)` the model runs at; the motion encoding is relative to it.
    pub model_resolution: [usize; 2],
}

impl Cotracker3Config {
    /// The official offline model (`scaled_offline.pth`: window 60).
    pub fn official_offline() -> Cotracker3Config {
        Self::official(60)
    }

    /// The official online model's sizes (`scaled_online.pth`: window 16).
    pub fn official_online() -> Cotracker3Config {
        Self::official(16)
    }

    fn official(window_len: usize) -> Cotracker3Config {
        Cotracker3Config {
            encoder: CotrackerEncoderConfig::official(),
            update: UpdateFormerConfig {
                input_dim: 1110,
                hidden: 384,
                heads: 8,
                time_depth: 3,
                space_depth: 3,
                mlp_ratio: 4.0,
                virtual_tracks: 64,
            },
            window_len,
            corr_radius: 3,
            corr_levels: 4,
            corr_hidden: 384,
            corr_out: 256,
            model_resolution: [384, 512],
        }
    }

    /// Side of a support patch.
    pub fn patch(&self) -> usize {
        2 * self.corr_radius + 1
    }

    /// The transformer's input width these sizes imply: visibility, confidence, the correlation embeddings
    /// of every level and the motion encoding.
    pub fn implied_input_dim(&self) -> usize {
        2 + self.corr_levels * self.corr_out + 4 * (1 + 2 * POSENC_DEGREES)
    }
}

/// Everything the parity tests look at.
#[derive(Debug, Clone)]
pub struct TrackTrace {
    /// The encoder's raw output for every frame, `[B·T, C, H/stride, W/stride]` (before normalisation).
    pub features: Tensor<4>,
    /// The time embedding at the clip's length, `[1, T, input_dim]`.
    pub time_embedding: Tensor<3>,
    /// Refinement iteration 0, per level: the correlation MLP's input `[B, T, N, (2r+1)⁴]` and output
    /// `[B, T, N, corr_out]`.
    pub corr_in: Vec<Tensor<4>>,
    pub corr_out: Vec<Tensor<4>>,
    /// Iteration 0: the update transformer's input `[B, N, T, input_dim]` and output `[B, N, T, 4]`.
    pub update_in: Tensor<4>,
    pub update_out: Tensor<4>,
    /// Tracks `[B, T, N, 2]` in input pixels, visibility and confidence `[B, T, N]`.
    pub coords: Tensor<4>,
    pub visibility: Tensor<3>,
    pub confidence: Tensor<3>,
}

#[derive(Module, Debug)]
pub struct Cotracker3 {
    fnet: CotrackerEncoder,
    corr_fc1: Linear,
    corr_fc2: Linear,
    updateformer: UpdateFormer,
    /// `[1, window_len, input_dim]`, a buffer of the checkpoint.
    pub(crate) time_emb: burn::module::Param<Tensor<3>>,
    pub(crate) stride: usize,
    radius: usize,
    levels: usize,
    model_resolution: [usize; 2],
}

/// Encoded frames: the raw encoder output `[F, C, H/stride, W/stride]` and the normalised pyramid.
#[derive(Debug, Clone)]
pub struct Encoded {
    pub features: Tensor<4>,
    pub pyramid: Vec<Tensor<4>>,
}

impl Encoded {
    /// The rows `frames` of every level, in that order.
    pub fn select(&self, frames: &[usize]) -> Encoded {
        let device = self.features.device();
        let rows: Vec<i64> = frames.iter().map(|&f| f as i64).collect();
        let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [frames.len()]), &device);
        Encoded {
            features: self.features.clone().select(0, rows.clone()),
            pyramid: self
                .pyramid
                .iter()
                .map(|level| level.clone().select(0, rows.clone()))
                .collect(),
        }
    }
}

/// What every mode computes once per clip.
pub(crate) struct Prepared {
    pub(crate) features: Tensor<4>,
    pub(crate) pyramid: Vec<Tensor<4>>,
    /// `[B, N]`: each query's frame.
    pub(crate) frame_of: Tensor<2, Int>,
    /// `[B, N, 2]`: the query points in feature pixels.
    pub(crate) start: Tensor<3>,
    /// Per level, `[B·N, C, (2r+1)²]`.
    pub(crate) support: Vec<Tensor<3>>,
}

/// Iteration 0's intermediates.
pub(crate) struct FirstIteration {
    pub(crate) corr_in: Vec<Tensor<4>>,
    pub(crate) corr_out: Vec<Tensor<4>>,
    pub(crate) update_in: Tensor<4>,
    pub(crate) update_out: Tensor<4>,
}

/// One window's refined estimates: coords in feature pixels, logits.
pub(crate) struct Refined {
    pub(crate) coords: Tensor<4>,
    pub(crate) visibility: Tensor<3>,
    pub(crate) confidence: Tensor<3>,
    pub(crate) time_embedding: Tensor<3>,
    pub(crate) first: Option<FirstIteration>,
}

impl TrackTrace {
    fn new(
        features: Tensor<4>,
        refined: Refined,
        stride: usize,
        [b, n, t]: [usize; 3],
    ) -> TrackTrace {
        let device = features.device();
        let empty = || Tensor::<4>::zeros([b, n, t, 0], &device);
        let (corr_in, corr_out, update_in, update_out) = match refined.first {
            Some(f) => (f.corr_in, f.corr_out, f.update_in, f.update_out),
            None => (Vec::new(), Vec::new(), empty(), empty()),
        };
        TrackTrace {
            features,
            time_embedding: refined.time_embedding,
            corr_in,
            corr_out,
            update_in,
            update_out,
            coords: refined.coords.mul_scalar(stride as f32),
            visibility: sigmoid(refined.visibility),
            confidence: sigmoid(refined.confidence),
        }
    }
}

impl Cotracker3 {
    /// Builds the model from a checkpoint's tensors (the state dict's own keys, no prefix).
    pub fn load(ws: &mut WeightSource, cfg: &Cotracker3Config) -> Cotracker3 {
        let patch4 = cfg.patch().pow(4);
        Cotracker3 {
            fnet: CotrackerEncoder::load(ws, "fnet", &cfg.encoder),
            corr_fc1: Linear::load(ws, "corr_mlp.fc1", patch4, cfg.corr_hidden, true),
            corr_fc2: Linear::load(ws, "corr_mlp.fc2", cfg.corr_hidden, cfg.corr_out, true),
            updateformer: UpdateFormer::load(ws, "updateformer", &cfg.update),
            time_emb: ws.param("time_emb", [1, cfg.window_len, cfg.update.input_dim]),
            stride: cfg.encoder.stride,
            radius: cfg.corr_radius,
            levels: cfg.corr_levels,
            model_resolution: cfg.model_resolution,
        }
    }

    /// Loads a CoTracker3 checkpoint strictly: every missing, mis-shaped or unexpected key is reported.
    pub fn from_checkpoint(
        checkpoint: &Checkpoint,
        cfg: &Cotracker3Config,
        device: &Device,
    ) -> Result<Cotracker3, WeightError> {
        if cfg.implied_input_dim() != cfg.update.input_dim {
            return Err(WeightError::Unsupported {
                path: checkpoint.path.clone(),
                reason: format!(
                    "inconsistent CoTracker3 sizes: {} correlation levels × {} plus 86 is not the transformer input width {}",
                    cfg.corr_levels, cfg.corr_out, cfg.update.input_dim
                ),
            });
        }
        if cfg.corr_radius > MAX_RADIUS {
            return Err(WeightError::Unsupported {
                path: checkpoint.path.clone(),
                reason: format!(
                    "CoTracker3 support radius {} exceeds the correlation kernel's {MAX_RADIUS}",
                    cfg.corr_radius
                ),
            });
        }
        let mut ws = WeightSource::new(checkpoint, device);
        let model = Cotracker3::load(&mut ws, cfg);
        ws.finish(|_| false)?;
        Ok(model)
    }

    /// The keys and shapes `cfg` needs, without weights.
    pub fn expected_keys(cfg: &Cotracker3Config, device: &Device) -> Vec<(String, Vec<usize>)> {
        let mut ws = WeightSource::probe(device);
        let _ = Cotracker3::load(&mut ws, cfg);
        ws.requested().to_vec()
    }

    /// `(height, width)` the model runs at.
    pub fn model_resolution(&self) -> [usize; 2] {
        self.model_resolution
    }

    /// The reference's `interpolate_time_embed`: the embedding at `frames` rows (linear,
    /// align_corners=False); the stored one when `frames` is the window.
    pub fn time_embedding(&self, frames: usize) -> Tensor<3> {
        let embedding = self.time_emb.val();
        let [_, window, dim] = embedding.dims();
        if frames == window {
            return embedding;
        }
        let taps = pytorch_linear(window, frames);
        apply_axis_taps(embedding.reshape([1, 1, window, dim]), 2, &taps).reshape([1, frames, dim])
    }

    /// The features of one support patch per query at its own frame: `[B·N, (2r+1)², C]` per level.
    pub(crate) fn query_patches(
        &self,
        pyramid: &[Tensor<4>],
        frames_of_queries: Tensor<1, Int>,
        centres: Tensor<3>,
    ) -> Vec<Tensor<3>> {
        pyramid
            .iter()
            .enumerate()
            .map(|(level, maps)| {
                let at_query = maps.clone().select(0, frames_of_queries.clone());
                let points = patch_points(
                    centres.clone().div_scalar((1u32 << level) as f32),
                    self.radius,
                );
                sample_border(at_query, points)
            })
            .collect()
    }

    /// Features of every frame (raw and as the normalised pyramid), each query's frame as an index into
    /// the `B·frames` feature maps, its start point in feature pixels and its support patches.
    pub(crate) fn prepare(&self, video: Tensor<5>, queries: Tensor<3>) -> Prepared {
        self.prepare_from(video, queries, 0)
    }

    /// [`Cotracker3::prepare`] for a chunk whose first frame is frame `offset` of the stream: each query's
    /// support patch is sampled at its frame minus `offset`, clamped to the chunk (as the reference's
    /// border-padded sampling does; patches outside the chunk are masked by the caller).
    pub(crate) fn prepare_from(
        &self,
        video: Tensor<5>,
        queries: Tensor<3>,
        offset: usize,
    ) -> Prepared {
        let [b, t, c, h, w] = video.dims();
        let encoded = self.encode(video.reshape([b * t, c, h, w]));
        self.prepare_encoded(encoded, b, t, queries, offset)
    }

    /// The features of `frames` `[F, 3, H, W]` (values 0..255, H and W multiples of the stride): the raw
    /// encoder output and the normalised pyramid. Frames are independent, so a frame shared by several
    /// clips is encoded once and its rows selected per clip ([`Encoded::select`]).
    pub fn encode(&self, frames: Tensor<4>) -> Encoded {
        let [_, _, h, w] = frames.dims();
        assert!(
            h % self.stride == 0 && w % self.stride == 0,
            "video frames {h}×{w} are not multiples of the stride {}",
            self.stride
        );
        let features = self
            .fnet
            .forward(frames.div_scalar(255.0).mul_scalar(2.0) - 1.0);
        let mut pyramid = vec![normalise_channels(features.clone())];
        for _ in 1..self.levels {
            let coarser = average_pool2(pyramid[pyramid.len() - 1].clone());
            pyramid.push(coarser);
        }
        Encoded { features, pyramid }
    }

    /// [`Cotracker3::prepare_from`] on frames already encoded, `b` clips of `t` frames.
    pub(crate) fn prepare_encoded(
        &self,
        encoded: Encoded,
        b: usize,
        t: usize,
        queries: Tensor<3>,
        offset: usize,
    ) -> Prepared {
        let Encoded { features, pyramid } = encoded;
        let n = queries.dims()[1];
        let device = queries.device();
        // Each query's frame (truncated, as `.long()`), and as an index into the B·T frames.
        let frame_of: Tensor<2, Int> = queries.clone().slice_dim(2, 0..1).reshape([b, n]).int();
        let batch_base = Tensor::<1, Int>::arange(0..b as i64, &device)
            .mul_scalar(t as i64)
            .reshape([b, 1]);
        let local = frame_of
            .clone()
            .sub_scalar(offset as i64)
            .clamp(0, t as i64 - 1);
        let frames_of_queries = (local + batch_base).reshape([b * n]);
        let start = queries.slice_dim(2, 1..3).div_scalar(self.stride as f32);
        let support = self
            .query_patches(
                &pyramid,
                frames_of_queries,
                start.clone().reshape([b * n, 1, 2]),
            )
            .into_iter()
            .map(|s| s.swap_dims(1, 2))
            .collect();
        Prepared {
            features,
            pyramid,
            frame_of,
            start,
            support,
        }
    }

    /// The refinement loop over one window of `s` frames: `pyramid` holds the window's `B·s` feature maps
    /// per level, `support` the queries' patches `[B·N, C, (2r+1)²]`; `coords` (feature pixels),
    /// `visibility` and `confidence` (logits) are the starting estimates. Returns the refined ones and, when
    /// `keep` is set, the intermediates of iteration 0.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn refine(
        &self,
        pyramid: &[Tensor<4>],
        support: &[Tensor<3>],
        mut coords: Tensor<4>,
        mut visibility: Tensor<3>,
        mut confidence: Tensor<3>,
        iters: usize,
        keep: bool,
    ) -> Refined {
        let [b, t, n, _] = coords.dims();
        let device = coords.device();
        let r2 = (2 * self.radius + 1).pow(2);
        let time_embedding = self.time_embedding(t);
        let [model_h, model_w] = self.model_resolution;
        let motion_scale = Tensor::<1>::from_data(
            TensorData::new(
                vec![
                    (model_w as f32) / self.stride as f32,
                    (model_h as f32) / self.stride as f32,
                ],
                [2],
            ),
            &device,
        )
        .reshape([1, 1, 1, 2]);
        // The queries' patches in the correlation op's layout `[B, N, C, (2r+1)²]`, made once for all
        // iterations (the stored ones are a transposed view).
        let patches: Vec<Tensor<4>> = pyramid
            .iter()
            .zip(support)
            .map(|(maps, s)| s.clone().reshape([b, n, maps.dims()[1], r2]))
            .collect();
        let mut first = None;
        for iteration in 0..iters {
            let (mut corr_in, mut corr_out) = (Vec::new(), Vec::new());
            let mut embeddings = Vec::with_capacity(self.levels);
            for (level, (maps, patches)) in pyramid.iter().zip(&patches).enumerate() {
                let centres = coords
                    .clone()
                    .reshape([b * t, n, 2])
                    .div_scalar((1u32 << level) as f32);
                let volume =
                    correlation_volume(maps.clone(), centres, patches.clone(), self.radius)
                        .expect(
                            "CoTracker3's shapes fit the correlation op (radius checked at load)",
                        )
                        .reshape([b, t, n, r2 * r2]);
                let embedded = self
                    .corr_fc2
                    .forward(gelu(self.corr_fc1.forward(volume.clone())));
                if keep && iteration == 0 {
                    corr_in.push(volume);
                    corr_out.push(embedded.clone());
                }
                embeddings.push(embedded);
            }
            let zero = Tensor::<4>::zeros([b, 1, n, 2], &device);
            let (forward, backward) = if t > 1 {
                let earlier = coords.clone().slice_dim(1, 0..t - 1);
                let later = coords.clone().slice_dim(1, 1..t);
                (
                    Tensor::cat(vec![earlier.clone() - later.clone(), zero.clone()], 1),
                    Tensor::cat(vec![zero, later - earlier], 1),
                )
            } else {
                (zero.clone(), zero)
            };
            let motion = Tensor::cat(
                vec![
                    forward / motion_scale.clone(),
                    backward / motion_scale.clone(),
                ],
                3,
            );
            let mut parts = vec![
                visibility.clone().reshape([b, t, n, 1]),
                confidence.clone().reshape([b, t, n, 1]),
            ];
            parts.extend(embeddings);
            parts.push(motion_encoding(motion));
            let input = Tensor::cat(parts, 3).swap_dims(1, 2)
                + time_embedding
                    .clone()
                    .reshape([1, 1, t, time_embedding.dims()[2]]);
            let delta = self.updateformer.forward(input.clone());
            if keep && iteration == 0 {
                first = Some(FirstIteration {
                    corr_in,
                    corr_out,
                    update_in: input,
                    update_out: delta.clone(),
                });
            }
            let delta = delta.swap_dims(1, 2);
            coords = coords + delta.clone().slice_dim(3, 0..2);
            visibility = visibility + delta.clone().slice_dim(3, 2..3).reshape([b, t, n]);
            confidence = confidence + delta.slice_dim(3, 3..4).reshape([b, t, n]);
        }
        Refined {
            coords,
            visibility,
            confidence,
            time_embedding,
            first,
        }
    }

    /// Tracks `queries` through `video` in one window (the offline model) with `iters` refinement
    /// iterations, keeping the intermediates.
    pub fn trace(&self, video: Tensor<5>, queries: Tensor<3>, iters: usize) -> TrackTrace {
        let [b, t, ..] = video.dims();
        let prepared = self.prepare(video, queries);
        self.trace_prepared(prepared, b, t, iters)
    }

    fn trace_prepared(&self, prepared: Prepared, b: usize, t: usize, iters: usize) -> TrackTrace {
        let n = prepared.start.dims()[1];
        let device = prepared.start.device();
        let coords = prepared
            .start
            .clone()
            .reshape([b, 1, n, 2])
            .expand([b, t, n, 2]);
        let zeros = Tensor::<3>::zeros([b, t, n], &device);
        let refined = self.refine(
            &prepared.pyramid,
            &prepared.support,
            coords,
            zeros.clone(),
            zeros,
            iters,
            true,
        );
        TrackTrace::new(prepared.features, refined, self.stride, [b, n, t])
    }

    /// Tracks, visibility and confidence of `b` clips of `t` encoded frames in one window (the offline
    /// model).
    pub fn track_encoded(
        &self,
        encoded: Encoded,
        b: usize,
        t: usize,
        queries: Tensor<3>,
        iters: usize,
    ) -> (Tensor<4>, Tensor<3>, Tensor<3>) {
        let trace =
            self.trace_prepared(self.prepare_encoded(encoded, b, t, queries, 0), b, t, iters);
        (trace.coords, trace.visibility, trace.confidence)
    }

    /// Tracks and visibility/confidence only (see [`Cotracker3::trace`]).
    pub fn track(
        &self,
        video: Tensor<5>,
        queries: Tensor<3>,
        iters: usize,
    ) -> (Tensor<4>, Tensor<3>, Tensor<3>) {
        let trace = self.trace(video, queries, iters);
        (trace.coords, trace.visibility, trace.confidence)
    }
}
