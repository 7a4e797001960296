//! CoTracker3's online model over a whole clip in sliding windows (the reference's
//! `CoTrackerThreeOnline.forward(…, is_online=False)`): the clip is padded with its last frame to a multiple
//! of the window, windows of `window_len` frames advance by half a window, each starts from the previous
//! window's estimates for the queries it has already seen, and a query's support patch takes part only once
//! its frame has been reached.

use burn::prelude::*;
use burn::tensor::activation::sigmoid;

use crate::cotracker3::{Cotracker3, Prepared, Refined, TrackTrace};

/// The online model fed chunk by chunk (the reference's `init_video_online_processing()` then
/// `forward(…, is_online=True)` on chunks `[0, S)`, `[S/2, 3S/2)`, …): query patches are gathered as their
/// frames arrive, and each chunk starts from the estimates of the one before.
pub struct OnlineSession<'m> {
    model: &'m Cotracker3,
    /// First frame of the next chunk's window.
    index: usize,
    /// Per level, the accumulated support patches `[B·N, C, (2r+1)²]`.
    support: Option<Vec<Tensor<3>>>,
    /// Estimates so far.
    estimates: Option<Estimates>,
}

/// Estimates so far: tracks in pixels `[B, frames, N, 2]`, visibility and confidence logits `[B, frames, N]`.
#[derive(Clone)]
struct Estimates {
    coords: Tensor<4>,
    visibility: Tensor<3>,
    confidence: Tensor<3>,
}

impl Estimates {
    fn zeros(b: usize, frames: usize, n: usize, device: &Device) -> Estimates {
        Estimates {
            coords: Tensor::zeros([b, frames, n, 2], device),
            visibility: Tensor::zeros([b, frames, n], device),
            confidence: Tensor::zeros([b, frames, n], device),
        }
    }

    /// `extra` more frames of zeros.
    fn grow(self, extra: usize) -> Estimates {
        if extra == 0 {
            return self;
        }
        let [b, _, n, _] = self.coords.dims();
        let device = self.coords.device();
        Estimates {
            coords: Tensor::cat(
                vec![self.coords, Tensor::zeros([b, extra, n, 2], &device)],
                1,
            ),
            visibility: Tensor::cat(
                vec![self.visibility, Tensor::zeros([b, extra, n], &device)],
                1,
            ),
            confidence: Tensor::cat(
                vec![self.confidence, Tensor::zeros([b, extra, n], &device)],
                1,
            ),
        }
    }

    /// The starting estimates of the window at frame `start` (feature pixels, logits): the query points
    /// and zeros, except for the queries whose frame comes before the end of the overlap with the previous
    /// window, which start from that window's estimates (the last overlapping frame repeated).
    fn window_start(
        &self,
        prepared: &Prepared,
        start: usize,
        window: usize,
        step: usize,
        stride: usize,
    ) -> (Tensor<4>, Tensor<3>, Tensor<3>) {
        let [b, n, _] = prepared.start.dims();
        let device = prepared.start.device();
        let coords = prepared
            .start
            .clone()
            .reshape([b, 1, n, 2])
            .expand([b, window, n, 2]);
        let zeros = Tensor::<3>::zeros([b, window, n], &device);
        if start == 0 {
            return (coords, zeros.clone(), zeros);
        }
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
        let kept = self
            .coords
            .clone()
            .div_scalar(stride as f32)
            .slice_dim(1, start..start + overlap);
        let last = kept
            .clone()
            .slice_dim(1, overlap - 1..overlap)
            .expand([b, step, n, 2]);
        let coords = coords.mask_where(
            seen.clone().reshape([b, 1, n, 1]).expand([b, window, n, 2]),
            Tensor::cat(vec![kept, last], 1),
        );
        let seen = seen.expand([b, window, n]);
        (
            coords,
            zeros
                .clone()
                .mask_where(seen.clone(), carried(self.visibility.clone())),
            zeros.mask_where(seen, carried(self.confidence.clone())),
        )
    }

    /// Writes the first `kept` frames of a window's refined estimates (feature pixels) at frame `start`.
    fn write(self, refined: &Refined, start: usize, kept: usize, stride: usize) -> Estimates {
        let [b, _, n, _] = self.coords.dims();
        Estimates {
            coords: self.coords.slice_assign(
                [0..b, start..start + kept, 0..n, 0..2],
                refined
                    .coords
                    .clone()
                    .slice_dim(1, 0..kept)
                    .mul_scalar(stride as f32),
            ),
            visibility: self.visibility.slice_assign(
                [0..b, start..start + kept, 0..n],
                refined.visibility.clone().slice_dim(1, 0..kept),
            ),
            confidence: self.confidence.slice_assign(
                [0..b, start..start + kept, 0..n],
                refined.confidence.clone().slice_dim(1, 0..kept),
            ),
        }
    }
}

/// The patches of the queries whose frame comes before `end`; the others are zero.
fn reached_before(prepared: &Prepared, support: &[Tensor<3>], end: usize) -> Vec<Tensor<3>> {
    let [b, n, _] = prepared.start.dims();
    let reached = prepared
        .frame_of
        .clone()
        .lower_elem(end as i64)
        .float()
        .reshape([b * n, 1, 1]);
    support
        .iter()
        .map(|s| s.clone() * reached.clone())
        .collect()
}

impl Cotracker3 {
    /// Tracks `queries` through `video` in sliding windows; the intermediates are those of the first
    /// window.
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
        let mut estimates = Estimates::zeros(b, t, n, &device);
        let mut first: Option<Refined> = None;
        for index in 0..windows.max(0) as usize {
            let start = index * step;
            let (coords, visibility, confidence) =
                estimates.window_start(&prepared, start, window, step, self.stride);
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
            let support = reached_before(&prepared, &prepared.support, start + window);
            let refined = self.refine(
                &pyramid,
                &support,
                coords,
                visibility,
                confidence,
                iters,
                index == 0,
            );
            estimates = estimates.write(&refined, start, (t - start).min(window), self.stride);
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
            coords: estimates.coords,
            visibility: sigmoid(estimates.visibility),
            confidence: sigmoid(estimates.confidence),
        }
    }

    /// A new online session (the reference's `init_video_online_processing`).
    pub fn online(&self) -> OnlineSession<'_> {
        OnlineSession {
            model: self,
            index: 0,
            support: None,
            estimates: None,
        }
    }
}

impl OnlineSession<'_> {
    /// Feeds the next chunk (at most a window of frames; consecutive chunks overlap by half a window) and
    /// returns the tracks of every frame so far `[B, frames, N, 2]`, visibility and confidence `[B, frames, N]`.
    pub fn step(
        &mut self,
        chunk: Tensor<5>,
        queries: Tensor<3>,
        iters: usize,
    ) -> (Tensor<4>, Tensor<3>, Tensor<3>) {
        let model = self.model;
        let [b, t, c, h, w] = chunk.dims();
        let n = queries.dims()[1];
        let device = chunk.device();
        let window = model.time_emb.val().dims()[1];
        let step = (window / 2).max(1);
        assert!(
            t <= window,
            "online chunks hold at most {window} frames, got {t}"
        );
        let chunk = if t < window {
            let last = chunk
                .clone()
                .slice_dim(1, t - 1..t)
                .expand([b, window - t, c, h, w]);
            Tensor::cat(vec![chunk, last], 1)
        } else {
            chunk
        };
        let estimates = match self.estimates.take() {
            None => Estimates::zeros(b, t, n, &device),
            Some(previous) => previous.grow(step.min(t.saturating_sub(step))),
        };

        let index = self.index;
        let prepared = model.prepare_from(chunk, queries, index);
        // Patches of the queries whose frame arrived with this chunk join the accumulated ones.
        let left = if index == 0 { 0 } else { index + step };
        let arrived = (prepared
            .frame_of
            .clone()
            .greater_equal_elem(left as i64)
            .float()
            * prepared
                .frame_of
                .clone()
                .lower_elem((index + window) as i64)
                .float())
        .reshape([b * n, 1, 1]);
        let support: Vec<Tensor<3>> = match self.support.take() {
            None => prepared
                .support
                .iter()
                .map(|s| s.clone() * arrived.clone())
                .collect(),
            Some(previous) => previous
                .into_iter()
                .zip(&prepared.support)
                .map(|(p, s)| p + s.clone() * arrived.clone())
                .collect(),
        };

        let (coords, visibility, confidence) =
            estimates.window_start(&prepared, index, window, step, model.stride);
        let masked = reached_before(&prepared, &support, index + window);
        let refined = model.refine(
            &prepared.pyramid,
            &masked,
            coords,
            visibility,
            confidence,
            iters,
            false,
        );
        let estimates = estimates.write(&refined, index, t, model.stride);
        self.index += step;
        self.support = Some(support);
        self.estimates = Some(estimates.clone());
        (
            estimates.coords,
            sigmoid(estimates.visibility),
            sigmoid(estimates.confidence),
        )
    }
}
