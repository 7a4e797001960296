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
//!
//! # Shapes
//! - video `[B, T, 3, H, W]`, values 0..255 (H and W multiples of the stride); queries `[B, N, 3]`
//!   `(t, x, y)` in pixels → tracks `[B, T, N, 2]` (x, y), visibility and confidence `[B, T, N]` in (0, 1).

use burn::prelude::*;
use burn::tensor::activation::{gelu, sigmoid};
use deltavla_core::taps::pytorch_linear;

use crate::cotracker_encoder::{CotrackerEncoder, CotrackerEncoderConfig};
use crate::cotracker_update::{UpdateFormer, UpdateFormerConfig};
use crate::layers::Linear;
use crate::resample::resample_axis;
use crate::weights::{Checkpoint, WeightError, WeightSource};

/// Frequencies of the motion encoding: `2^0 … 2^(POSENC_DEGREES − 1)`.
const POSENC_DEGREES: usize = 10;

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
    time_emb: burn::module::Param<Tensor<3>>,
    stride: usize,
    radius: usize,
    levels: usize,
    model_resolution: [usize; 2],
}

/// Bilinear samples of `maps` `[M, C, H, W]` at `points` `[M, P, 2]` (x, y in pixels; align_corners=True;
/// coordinates clamped to the border, as `grid_sample` with border padding) → `[M, P, C]`.
fn sample_border(maps: Tensor<4>, points: Tensor<3>) -> Tensor<3> {
    let [m, c, h, w] = maps.dims();
    let p = points.dims()[1];
    let x = points
        .clone()
        .slice_dim(2, 0..1)
        .reshape([m, p])
        .clamp(0.0, (w - 1) as f32);
    let y = points
        .slice_dim(2, 1..2)
        .reshape([m, p])
        .clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (x.clone().floor(), y.clone().floor());
    let (fx, fy) = (
        (x - x0.clone()).reshape([m, 1, p]),
        (y - y0.clone()).reshape([m, 1, p]),
    );
    let (x0, y0) = (x0.int(), y0.int());
    let x1 = x0.clone().add_scalar(1).clamp_max((w - 1) as i32);
    let y1 = y0.clone().add_scalar(1).clamp_max((h - 1) as i32);
    let flat = maps.reshape([m, c, h * w]);
    let at = |yi: Tensor<2, Int>, xi: Tensor<2, Int>| -> Tensor<3> {
        let index = (yi.mul_scalar(w as i32) + xi)
            .reshape([m, 1, p])
            .expand([m, c, p]);
        flat.clone().gather(2, index)
    };
    let (gx, gy) = (fx.clone().neg() + 1.0, fy.clone().neg() + 1.0);
    let sampled = at(y0.clone(), x0.clone()) * gx.clone() * gy.clone()
        + at(y0, x1.clone()) * fx.clone() * gy
        + at(y1.clone(), x0) * gx * fy.clone()
        + at(y1, x1) * fx * fy;
    sampled.swap_dims(1, 2)
}

/// The `(2r+1)²` offsets of a support patch, `(a − r, b − r)` for a, b in 0..2r+1, as (x, y) pairs in
/// row-major (a, b) order.
fn patch_offsets(radius: usize) -> Vec<[f32; 2]> {
    let side = 2 * radius + 1;
    (0..side * side)
        .map(|k| {
            [
                (k / side) as f32 - radius as f32,
                (k % side) as f32 - radius as f32,
            ]
        })
        .collect()
}

/// `[M, P, 2]` centres → `[M, P·(2r+1)², 2]` patch points around each centre.
fn patch_points(centres: Tensor<3>, radius: usize) -> Tensor<3> {
    let [m, p, _] = centres.dims();
    let offsets = patch_offsets(radius);
    let r2 = offsets.len();
    let offsets = Tensor::<3>::from_data(
        TensorData::new(offsets.concat(), [1, r2, 2]),
        &centres.device(),
    );
    (centres.reshape([m, p, 1, 2]) + offsets.unsqueeze::<4>()).reshape([m, p * r2, 2])
}

/// Per-pixel L2 normalisation over channels of `[M, C, H, W]` (norms below 1e-6 are taken as 1e-6).
fn normalise_channels(x: Tensor<4>) -> Tensor<4> {
    let norm = x.clone().powi_scalar(2).sum_dim(1).clamp_min(1e-12).sqrt();
    x / norm
}

/// 2 × 2 average pooling with stride 2 (`F.avg_pool2d(x, 2, stride=2)`: an odd last row or column is dropped).
fn average_pool2(x: Tensor<4>) -> Tensor<4> {
    let [m, c, h, w] = x.dims();
    let (h2, w2) = (h / 2, w / 2);
    x.slice([0..m, 0..c, 0..2 * h2, 0..2 * w2])
        .reshape([m, c, h2, 2, w2, 2])
        .mean_dim(5)
        .mean_dim(3)
        .reshape([m, c, h2, w2])
}

/// `posenc(x, 0, POSENC_DEGREES)` of the last axis (4 values): `[x, sin(x·2^s), sin(x·2^s + π/2)]`, the
/// scaled copies ordered scale-major.
fn motion_encoding(x: Tensor<4>) -> Tensor<4> {
    let d = x.dims()[3];
    let scales: Vec<f32> = (0..POSENC_DEGREES)
        .flat_map(|s| std::iter::repeat_n((1u32 << s) as f32, d))
        .collect();
    let scales = Tensor::<1>::from_data(TensorData::new(scales, [POSENC_DEGREES * d]), &x.device())
        .reshape([1, 1, 1, POSENC_DEGREES * d]);
    let scaled = x.clone().repeat_dim(3, POSENC_DEGREES) * scales;
    let shifted = scaled.clone() + std::f32::consts::FRAC_PI_2;
    Tensor::cat(vec![x, scaled.sin(), shifted.sin()], 3)
}

/// What every mode computes once per clip.
struct Prepared {
    features: Tensor<4>,
    pyramid: Vec<Tensor<4>>,
    /// `[B, N]`: each query's frame.
    frame_of: Tensor<2, Int>,
    /// `[B, N, 2]`: the query points in feature pixels.
    start: Tensor<3>,
    /// Per level, `[B·N, C, (2r+1)²]`.
    support: Vec<Tensor<3>>,
}

/// Iteration 0's intermediates.
struct FirstIteration {
    corr_in: Vec<Tensor<4>>,
    corr_out: Vec<Tensor<4>>,
    update_in: Tensor<4>,
    update_out: Tensor<4>,
}

/// One window's refined estimates: coords in feature pixels, logits.
struct Refined {
    coords: Tensor<4>,
    visibility: Tensor<3>,
    confidence: Tensor<3>,
    time_embedding: Tensor<3>,
    first: Option<FirstIteration>,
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
        resample_axis(embedding.reshape([1, 1, window, dim]), 2, &taps).reshape([1, frames, dim])
    }

    /// The features of one support patch per query at its own frame: `[B·N, (2r+1)², C]` per level.
    fn query_patches(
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
    fn prepare(&self, video: Tensor<5>, queries: Tensor<3>) -> Prepared {
        let [b, t, c, h, w] = video.dims();
        let n = queries.dims()[1];
        let device = video.device();
        assert!(
            h % self.stride == 0 && w % self.stride == 0,
            "video frames {h}×{w} are not multiples of the stride {}",
            self.stride
        );
        let features = self.fnet.forward(
            video
                .reshape([b * t, c, h, w])
                .div_scalar(255.0)
                .mul_scalar(2.0)
                - 1.0,
        );
        let mut pyramid = vec![normalise_channels(features.clone())];
        for _ in 1..self.levels {
            let coarser = average_pool2(pyramid[pyramid.len() - 1].clone());
            pyramid.push(coarser);
        }
        // Each query's frame (truncated, as `.long()`), and as an index into the B·T frames.
        let frame_of: Tensor<2, Int> = queries.clone().slice_dim(2, 0..1).reshape([b, n]).int();
        let batch_base = Tensor::<1, Int>::arange(0..b as i64, &device)
            .mul_scalar(t as i64)
            .reshape([b, 1]);
        let frames_of_queries = (frame_of.clone() + batch_base).reshape([b * n]);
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
    fn refine(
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
        let mut first = None;
        for iteration in 0..iters {
            let (mut corr_in, mut corr_out) = (Vec::new(), Vec::new());
            let mut embeddings = Vec::with_capacity(self.levels);
            for (level, maps) in pyramid.iter().enumerate() {
                let centres = coords
                    .clone()
                    .reshape([b * t, n, 2])
                    .div_scalar((1u32 << level) as f32);
                let around = sample_border(maps.clone(), patch_points(centres, self.radius));
                // [B·T, N·R², C] → [B·N, T·R², C], then against the query's patch: [B·N, T·R², R²].
                let cdim = around.dims()[2];
                let around = around
                    .reshape([b, t, n, r2, cdim])
                    .swap_dims(1, 2)
                    .reshape([b * n, t * r2, cdim]);
                let volume = around
                    .matmul(support[level].clone())
                    .reshape([b, n, t, r2 * r2])
                    .swap_dims(1, 2);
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
        let n = queries.dims()[1];
        let device = video.device();
        let prepared = self.prepare(video, queries);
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

    /// The online model's sliding windows over a whole clip (the reference's `forward(…, is_online=False)`
    /// of `CoTrackerThreeOnline`): the clip is padded with its last frame to a multiple of the window,
    /// windows of `window_len` frames advance by half a window, each starts from the previous window's
    /// estimates for the queries already seen, and a query's support patch takes part only once its frame
    /// has been reached. The intermediates are those of the first window.
    pub fn trace_windows(&self, video: Tensor<5>, queries: Tensor<3>, iters: usize) -> TrackTrace {
        let [b, t, c, h, w] = video.dims();
        let n = queries.dims()[1];
        let device = video.device();
        let window = self.time_emb.val().dims()[1];
        let step = (window / 2).max(1);
        let pad = (window - t % window) % window;
        let video = if pad > 0 {
            let last = video
                .clone()
                .slice_dim(1, t - 1..t)
                .expand([b, pad, c, h, w]);
            Tensor::cat(vec![video, last], 1)
        } else {
            video
        };
        let padded = t + pad;
        let prepared = self.prepare(video, queries);
        // Python's floor division: a clip shorter than half a window gets no window.
        let windows = (t as i64 - window as i64 + step as i64 - 1).div_euclid(step as i64) + 1;
        let mut coords_out = Tensor::<4>::zeros([b, t, n, 2], &device);
        let mut vis_out = Tensor::<3>::zeros([b, t, n], &device);
        let mut conf_out = Tensor::<3>::zeros([b, t, n], &device);
        let mut coords = prepared
            .start
            .clone()
            .reshape([b, 1, n, 2])
            .expand([b, window, n, 2]);
        let mut visibility = Tensor::<3>::zeros([b, window, n], &device);
        let mut confidence = Tensor::<3>::zeros([b, window, n], &device);
        let mut first: Option<Refined> = None;
        for index in 0..windows.max(0) as usize {
            let start = index * step;
            if start > 0 {
                let overlap = window - step;
                let seen = prepared
                    .frame_of
                    .clone()
                    .lower_elem((start + overlap) as i64)
                    .reshape([b, 1, n]);
                let carried = |values: Tensor<3>| -> Tensor<3> {
                    let kept = values.slice_dim(1, start..start + overlap);
                    let last = kept
                        .clone()
                        .slice_dim(1, overlap - 1..overlap)
                        .expand([b, step, n]);
                    Tensor::cat(vec![kept, last], 1)
                };
                let previous = coords_out.clone().div_scalar(self.stride as f32);
                let kept = previous.slice_dim(1, start..start + overlap);
                let last = kept
                    .clone()
                    .slice_dim(1, overlap - 1..overlap)
                    .expand([b, step, n, 2]);
                let carried_coords = Tensor::cat(vec![kept, last], 1);
                coords = coords.mask_where(
                    seen.clone().reshape([b, 1, n, 1]).expand([b, window, n, 2]),
                    carried_coords,
                );
                let seen3 = seen.expand([b, window, n]);
                visibility = visibility.mask_where(seen3.clone(), carried(vis_out.clone()));
                confidence = confidence.mask_where(seen3, carried(conf_out.clone()));
            }
            // The window's frames of every batch element, and the patches of the queries it has reached.
            let rows: Vec<i64> = (0..b)
                .flat_map(|bi| (start..start + window).map(move |f| (bi * padded + f) as i64))
                .collect();
            let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [b * window]), &device);
            let pyramid: Vec<Tensor<4>> = prepared
                .pyramid
                .iter()
                .map(|level| level.clone().select(0, rows.clone()))
                .collect();
            let reached = prepared
                .frame_of
                .clone()
                .lower_elem((start + window) as i64)
                .float()
                .reshape([b * n, 1, 1]);
            let support: Vec<Tensor<3>> = prepared
                .support
                .iter()
                .map(|s| s.clone() * reached.clone())
                .collect();
            let refined = self.refine(
                &pyramid,
                &support,
                coords.clone(),
                visibility.clone(),
                confidence.clone(),
                iters,
                index == 0,
            );
            let kept = (t - start).min(window);
            coords_out = coords_out.slice_assign(
                [0..b, start..start + kept, 0..n, 0..2],
                refined
                    .coords
                    .clone()
                    .slice_dim(1, 0..kept)
                    .mul_scalar(self.stride as f32),
            );
            vis_out = vis_out.slice_assign(
                [0..b, start..start + kept, 0..n],
                refined.visibility.clone().slice_dim(1, 0..kept),
            );
            conf_out = conf_out.slice_assign(
                [0..b, start..start + kept, 0..n],
                refined.confidence.clone().slice_dim(1, 0..kept),
            );
            if index == 0 {
                first = Some(refined);
            }
        }
        let first_iteration = first.as_mut().and_then(|f| f.first.take());
        let time_embedding = first
            .map(|f| f.time_embedding)
            .unwrap_or_else(|| self.time_embedding(window));
        let empty = || Tensor::<4>::zeros([b, n, window, 0], &device);
        let (corr_in, corr_out, update_in, update_out) = match first_iteration {
            Some(f) => (f.corr_in, f.corr_out, f.update_in, f.update_out),
            None => (Vec::new(), Vec::new(), empty(), empty()),
        };
        TrackTrace {
            features: prepared.features,
            time_embedding,
            corr_in,
            corr_out,
            update_in,
            update_out,
            coords: coords_out,
            visibility: sigmoid(vis_out),
            confidence: sigmoid(conf_out),
        }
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
