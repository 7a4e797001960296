//! Training batches streamed from the shards with bounded memory: a windowed shuffle. Each epoch the
//! training episodes are put in a seeded order and cut into windows of `window` episodes; a window's
//! samples (O_t, O_{t+n}, A_{t..t+K}, labels at t) are shuffled with a seed of their own, and the epoch is the
//! windows' samples one after the other. At most three windows are in memory (one being read, the one
//! batches are drawn from, the next when a batch straddles them), so memory depends on the window, not on
//! the dataset. The batch sequence is a function of (seed, window, position) alone: a checkpoint's position
//! resumes it exactly, whatever the thread timing.

use std::collections::VecDeque;
use std::sync::mpsc;
use std::sync::Arc;

use super::episode::{LoadedEpisode, DEPTH_GRID};
use crate::error::{Result, TrainError};

/// Where the loader is: checkpoints store it so a resumed run sees the same batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct LoaderPosition {
    pub epoch: u64,
    pub batch: u64,
}

/// One sample: an episode (its position in the stream's episode list) and a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleRef {
    pub episode: usize,
    pub t: usize,
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Batch {
    pub size: usize,
    /// `size × 3 × S × S` each, values in [0, 1].
    pub images_t: Vec<f32>,
    pub images_tn: Vec<f32>,
    /// `size × tokens per instruction`.
    pub tokens: Vec<u32>,
    /// `size × chunk × action_dim` (empty when the phase does not read actions).
    pub actions: Vec<f32>,
    /// `size × state_dim` at t (empty when the phase does not read the state).
    pub state: Vec<f32>,
    /// `size × 3 × S × S`, the wrist camera at t (empty unless read).
    pub wrist_t: Vec<f32>,
    /// `size × cells²`, when the shards have motion masks and the phase reads labels.
    pub mask_t: Option<Vec<f32>>,
    pub mask_tn: Option<Vec<f32>>,
    /// `size × DEPTH_GRID²` and `size × G² × C` (cell-major) at t and t+n, likewise.
    pub depth_t: Option<Vec<f32>>,
    pub depth_tn: Option<Vec<f32>>,
    pub semantics_t: Option<Vec<f32>>,
    pub semantics_tn: Option<Vec<f32>>,
    pub position: LoaderPosition,
}

/// A SplitMix64 stream: the shuffle must not depend on a crate's RNG algorithm.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Fisher–Yates permutation of `0..n` for (seed, epoch).
pub fn permutation(n: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut state = seed ^ epoch.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    for i in (1..n).rev() {
        let j = (splitmix(&mut state) % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
}

/// Reads episode `i` of the stream's episode list.
pub type EpisodeLoader = Arc<dyn Fn(usize) -> Result<LoadedEpisode> + Send + Sync>;

/// How samples are cut from episodes and batched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamShape {
    pub batch_size: usize,
    pub seed: u64,
    /// Episodes per shuffle window.
    pub window: usize,
    /// n: O_t is paired with O_{t+n}.
    pub gap: usize,
    /// K: actions A_{t..t+K}.
    pub chunk: usize,
    pub action_dim: usize,
}

/// The episodes a stream draws from: their lengths and instruction tokens (known before any is read).
pub struct SampleStream {
    frames: Vec<usize>,
    tokens: Vec<Vec<u32>>,
    shape: StreamShape,
    total: usize,
}

/// One window of an epoch's plan: its episodes and its shuffled samples.
struct WindowPlan {
    episodes: Vec<usize>,
    samples: Vec<SampleRef>,
}

struct LoadedWindow {
    epoch: u64,
    window: usize,
    episodes: Vec<(usize, LoadedEpisode)>,
}

impl LoadedWindow {
    fn episode(&self, i: usize) -> Option<&LoadedEpisode> {
        self.episodes
            .iter()
            .find(|(e, _)| *e == i)
            .map(|(_, ep)| ep)
    }
}

impl SampleStream {
    pub fn new(frames: Vec<usize>, tokens: Vec<Vec<u32>>, shape: StreamShape) -> SampleStream {
        let total = frames.iter().map(|f| f.saturating_sub(shape.gap)).sum();
        SampleStream {
            frames,
            tokens,
            shape: StreamShape {
                window: shape.window.max(1),
                batch_size: shape.batch_size.max(1),
                ..shape
            },
            total,
        }
    }

    /// Samples per epoch: every (episode, t) with t + gap inside the episode.
    pub fn samples(&self) -> usize {
        self.total
    }

    pub fn shape(&self) -> StreamShape {
        self.shape
    }

    pub fn episodes(&self) -> usize {
        self.frames.len()
    }

    /// Batches per epoch (a last partial batch is dropped; a dataset smaller than a batch repeats).
    pub fn batches_per_epoch(&self) -> u64 {
        (self.total / self.shape.batch_size).max(1) as u64
    }

    /// The position after `position`.
    pub fn next(&self, position: LoaderPosition) -> LoaderPosition {
        if position.batch + 1 >= self.batches_per_epoch() {
            LoaderPosition {
                epoch: position.epoch + 1,
                batch: 0,
            }
        } else {
            LoaderPosition {
                batch: position.batch + 1,
                ..position
            }
        }
    }

    fn plan(&self, epoch: u64) -> Vec<WindowPlan> {
        let order = permutation(self.frames.len(), self.shape.seed, epoch);
        order
            .chunks(self.shape.window)
            .enumerate()
            .map(|(w, episodes)| {
                let mut samples: Vec<SampleRef> = episodes
                    .iter()
                    .flat_map(|&e| {
                        (0..self.frames[e].saturating_sub(self.shape.gap))
                            .map(move |t| SampleRef { episode: e, t })
                    })
                    .collect();
                let salt = self.shape.seed ^ 0xA5A5_0000_0000_0000 ^ (w as u64 + 1);
                let shuffled = permutation(samples.len(), salt, epoch);
                samples = shuffled.into_iter().map(|i| samples[i]).collect();
                WindowPlan {
                    episodes: episodes.to_vec(),
                    samples,
                }
            })
            .collect()
    }

    /// (window, sample) of every sample of batch `position`, for the epoch's `plan`.
    fn batch_samples(
        &self,
        plan: &[WindowPlan],
        position: LoaderPosition,
    ) -> Vec<(usize, SampleRef)> {
        let bs = self.shape.batch_size;
        (0..bs)
            .map(|i| {
                let mut offset = (position.batch as usize * bs + i) % self.total.max(1);
                let mut window = 0;
                while offset >= plan[window].samples.len() {
                    offset -= plan[window].samples.len();
                    window += 1;
                }
                (window, plan[window].samples[offset])
            })
            .collect()
    }

    /// The samples of batch `position` (tests and the benchmark read the order without loading anything).
    pub fn batch_refs(&self, position: LoaderPosition) -> Vec<SampleRef> {
        let plan = self.plan(position.epoch);
        self.batch_samples(&plan, position)
            .into_iter()
            .map(|(_, s)| s)
            .collect()
    }

    /// Assembles one batch from loaded episodes.
    pub fn assemble<'a>(
        &self,
        samples: impl Iterator<Item = (&'a LoadedEpisode, &'a [u32], usize)>,
        position: LoaderPosition,
    ) -> Batch {
        let mut batch = Batch {
            position,
            ..Batch::default()
        };
        let (gap, chunk, dim) = (self.shape.gap, self.shape.chunk, self.shape.action_dim);
        let scale = scale_frame;
        for (ep, tokens, t) in samples {
            let plane = 3 * ep.image_size * ep.image_size;
            let tn = t + gap;
            scale(&ep.images[t * plane..(t + 1) * plane], &mut batch.images_t);
            scale(
                &ep.images[tn * plane..(tn + 1) * plane],
                &mut batch.images_tn,
            );
            batch.tokens.extend_from_slice(tokens);
            if !ep.actions.is_empty() {
                for k in 0..chunk {
                    // Past the end of the episode the last action repeats (the robot holds still).
                    let f = (t + k).min(ep.frames - 1);
                    batch
                        .actions
                        .extend_from_slice(&ep.actions[f * dim..(f + 1) * dim]);
                }
            }
            if !ep.wrist_images.is_empty() {
                scale(
                    &ep.wrist_images[t * plane..(t + 1) * plane],
                    &mut batch.wrist_t,
                );
            }
            if !ep.state.is_empty() {
                let n = ep.state.len() / ep.frames.max(1);
                batch.state.extend_from_slice(&ep.state[t * n..(t + 1) * n]);
            }
            if let Some(mask) = &ep.motion_mask {
                let cells = mask.len() / ep.frames.max(1);
                let as_f32 = |f: usize| {
                    mask[f * cells..(f + 1) * cells]
                        .iter()
                        .map(|&v| f32::from(v))
                };
                batch.mask_t.get_or_insert_with(Vec::new).extend(as_f32(t));
                batch
                    .mask_tn
                    .get_or_insert_with(Vec::new)
                    .extend(as_f32(tn));
            }
            if let Some(depth) = &ep.depth {
                let n = DEPTH_GRID * DEPTH_GRID;
                let later = ep.future_labels.then_some((tn, &mut batch.depth_tn));
                for (f, out) in std::iter::once((t, &mut batch.depth_t)).chain(later) {
                    out.get_or_insert_with(Vec::new)
                        .extend_from_slice(&depth[f * n..(f + 1) * n]);
                }
            }
            if let Some(semantics) = &ep.semantics {
                let n = semantics.len() / ep.frames.max(1);
                let later = ep.future_labels.then_some((tn, &mut batch.semantics_tn));
                for (f, out) in std::iter::once((t, &mut batch.semantics_t)).chain(later) {
                    out.get_or_insert_with(Vec::new).extend(
                        semantics[f * n..(f + 1) * n]
                            .iter()
                            .map(|&bits| half::f16::from_bits(bits).to_f32()),
                    );
                }
            }
            batch.size += 1;
        }
        batch
    }
}

/// Batches from a position on, read and assembled by background threads, delivered strictly in order.
pub struct Prefetcher {
    receiver: mpsc::Receiver<Result<Batch>>,
    _workers: Vec<std::thread::JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts at `start`; `threads` read a window's episodes in parallel; `depth` batches wait ready.
    pub fn start(
        stream: Arc<SampleStream>,
        loader: EpisodeLoader,
        start: LoaderPosition,
        threads: usize,
        depth: usize,
    ) -> Prefetcher {
        // Rendezvous: the reader holds one window while the assembler holds at most two.
        let (window_sender, windows) = mpsc::sync_channel::<Result<LoadedWindow>>(0);
        let (batch_sender, receiver) = mpsc::sync_channel(depth.max(1));
        let first_window = if stream.total <= stream.shape.batch_size {
            0
        } else {
            let plan = stream.plan(start.epoch);
            stream.batch_samples(&plan, start)[0].0
        };
        let reader = {
            let stream = Arc::clone(&stream);
            std::thread::spawn(move || {
                read_windows(
                    &stream,
                    &loader,
                    start.epoch,
                    first_window,
                    threads,
                    &window_sender,
                )
            })
        };
        let assembler = std::thread::spawn(move || {
            assemble_batches(&stream, start, &windows, &batch_sender);
        });
        Prefetcher {
            receiver,
            _workers: vec![reader, assembler],
        }
    }

    /// The next batch in order; an error if an episode could not be read or the workers are gone.
    pub fn next_batch(&mut self) -> Result<Batch> {
        self.receiver
            .recv()
            .map_err(|_| TrainError::Loader("the data loader stopped".into()))?
    }
}

/// Reads windows in stream order from (`epoch`, `window`) on, each window's episodes on `threads` threads.
fn read_windows(
    stream: &SampleStream,
    loader: &EpisodeLoader,
    mut epoch: u64,
    mut window: usize,
    threads: usize,
    sender: &mpsc::SyncSender<Result<LoadedWindow>>,
) {
    loop {
        let plan = stream.plan(epoch);
        while window < plan.len() {
            let wanted = &plan[window].episodes;
            let per_thread = wanted.len().div_ceil(threads.max(1)).max(1);
            let read: Result<Vec<(usize, LoadedEpisode)>> = std::thread::scope(|scope| {
                let parts: Vec<_> = wanted
                    .chunks(per_thread)
                    .map(|part| {
                        scope.spawn(move || {
                            part.iter()
                                .map(|&e| loader(e).map(|ep| (e, ep)))
                                .collect::<Result<Vec<_>>>()
                        })
                    })
                    .collect();
                let mut all = Vec::with_capacity(wanted.len());
                for part in parts {
                    let done = part
                        .join()
                        .map_err(|_| TrainError::Loader("an episode reader panicked".into()))??;
                    all.extend(done);
                }
                Ok(all)
            });
            let failed = read.is_err();
            let message = read.map(|episodes| LoadedWindow {
                epoch,
                window,
                episodes,
            });
            if sender.send(message).is_err() || failed {
                return;
            }
            window += 1;
        }
        epoch += 1;
        window = 0;
    }
}

/// Assembles batches from `start` on from the windows as they arrive.
fn assemble_batches(
    stream: &SampleStream,
    start: LoaderPosition,
    windows: &mpsc::Receiver<Result<LoadedWindow>>,
    sender: &mpsc::SyncSender<Result<Batch>>,
) {
    let mut held: VecDeque<LoadedWindow> = VecDeque::new();
    let mut position = start;
    let mut plan = stream.plan(position.epoch);
    loop {
        let samples = stream.batch_samples(&plan, position);
        let needed = |w: usize| samples.iter().any(|(x, _)| *x == w);
        // Windows of earlier epochs, and of this epoch before the first one this batch needs, are done.
        let first = samples.iter().map(|(w, _)| *w).min().unwrap_or(0);
        let wraps = stream.total <= stream.shape.batch_size;
        held.retain(|w| w.epoch == position.epoch && (wraps || w.window >= first));
        let last = samples.iter().map(|(w, _)| *w).max().unwrap_or(0);
        while !held
            .iter()
            .any(|w| w.epoch == position.epoch && w.window == last)
        {
            match windows.recv() {
                Ok(Ok(window)) => held.push_back(window),
                Ok(Err(e)) => {
                    let _ = sender.send(Err(e));
                    return;
                }
                Err(_) => return,
            }
        }
        let found: Option<Vec<(&LoadedEpisode, &[u32], usize)>> = samples
            .iter()
            .map(|(w, s)| {
                let window = held
                    .iter()
                    .find(|h| h.epoch == position.epoch && h.window == *w && needed(*w))?;
                Some((
                    window.episode(s.episode)?,
                    stream.tokens[s.episode].as_slice(),
                    s.t,
                ))
            })
            .collect();
        let message = found
            .map(|samples| stream.assemble(samples.into_iter(), position))
            .ok_or_else(|| TrainError::Loader("a batch's episode was not loaded".into()));
        if sender.send(message).is_err() {
            return;
        }
        let next = stream.next(position);
        if next.epoch != position.epoch {
            plan = stream.plan(next.epoch);
        }
        position = next;
    }
}

/// A planar u8 frame as the models take it: values in [0, 1]. The batch assembler and `train serve` both
/// call this, so a served observation reaches the model exactly as a training frame did.
pub(crate) fn scale_frame(frame: &[u8], out: &mut Vec<f32>) {
    out.extend(frame.iter().map(|&v| f32::from(v) / 255.0));
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Synthetic episode `e`: every pixel of frame t is `(e * 16 + t) % 256`, so a batch says where it came from.
    fn synthetic(e: usize, frames: usize) -> LoadedEpisode {
        let size = 2;
        LoadedEpisode {
            frames,
            image_size: size,
            images: (0..frames)
                .flat_map(|t| vec![((e * 16 + t) % 256) as u8; 3 * size * size])
                .collect(),
            actions: (0..frames * 2).map(|i| (e * 1000 + i) as f32).collect(),
            state: Vec::new(),
            wrist_images: Vec::new(),
            motion_mask: None,
            depth: None,
            semantics: None,
            future_labels: false,
        }
    }

    fn stream(
        episodes: usize,
        frames: usize,
        window: usize,
        batch_size: usize,
    ) -> Arc<SampleStream> {
        Arc::new(SampleStream::new(
            vec![frames; episodes],
            (0..episodes).map(|e| vec![e as u32]).collect(),
            StreamShape {
                batch_size,
                seed: 11,
                window,
                gap: 3,
                chunk: 4,
                action_dim: 2,
            },
        ))
    }

    fn loader(frames: usize, live: Arc<AtomicUsize>) -> EpisodeLoader {
        Arc::new(move |e| {
            live.fetch_add(1, Ordering::SeqCst);
            Ok(synthetic(e, frames))
        })
    }

    fn first_pixels(batch: &Batch) -> Vec<u8> {
        let plane = batch.images_t.len() / batch.size;
        (0..batch.size)
            .map(|i| (batch.images_t[i * plane] * 255.0).round() as u8)
            .collect()
    }

    #[test]
    fn permutations_are_seeded_and_complete() {
        let a = permutation(100, 7, 0);
        let mut sorted = a.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..100).collect::<Vec<_>>());
        assert_eq!(a, permutation(100, 7, 0));
        assert_ne!(a, permutation(100, 7, 1));
        assert_ne!(a, permutation(100, 8, 0));
    }

    #[test]
    fn an_epoch_visits_every_sample_once_and_windows_bound_the_episodes_in_use() {
        let (episodes, frames, window, bs) = (10, 8, 3, 5);
        let s = stream(episodes, frames, window, bs);
        assert_eq!(s.samples(), episodes * (frames - 3));
        let mut seen = Vec::new();
        for b in 0..s.batches_per_epoch() {
            let refs = s.batch_refs(LoaderPosition { epoch: 2, batch: b });
            // A batch draws from at most two windows' episodes.
            let mut eps: Vec<usize> = refs.iter().map(|r| r.episode).collect();
            eps.sort_unstable();
            eps.dedup();
            assert!(eps.len() <= 2 * window, "{eps:?}");
            seen.extend(refs.into_iter().map(|r| (r.episode, r.t)));
        }
        seen.sort_unstable();
        let expected: Vec<(usize, usize)> = (0..episodes)
            .flat_map(|e| (0..frames - 3).map(move |t| (e, t)))
            .collect();
        assert_eq!(seen, expected);
        assert_ne!(
            s.batch_refs(LoaderPosition { epoch: 0, batch: 0 }),
            s.batch_refs(LoaderPosition { epoch: 1, batch: 0 })
        );
    }

    #[test]
    fn prefetched_batches_match_the_plan_and_resume_exactly() {
        let (episodes, frames) = (7, 9);
        let s = stream(episodes, frames, 2, 4);
        let reads = Arc::new(AtomicUsize::new(0));
        let mut all = Prefetcher::start(
            Arc::clone(&s),
            loader(frames, Arc::clone(&reads)),
            LoaderPosition::default(),
            2,
            2,
        );
        let mut from_start = Vec::new();
        let mut position = LoaderPosition::default();
        for _ in 0..25 {
            let batch = all.next_batch().unwrap();
            assert_eq!(batch.position, position);
            let refs = s.batch_refs(position);
            let expected: Vec<u8> = refs
                .iter()
                .map(|r| ((r.episode * 16 + r.t) % 256) as u8)
                .collect();
            assert_eq!(first_pixels(&batch), expected);
            let tn: Vec<u8> = (0..batch.size)
                .map(|i| (batch.images_tn[i * 12] * 255.0).round() as u8)
                .collect();
            assert_eq!(tn, expected.iter().map(|v| v + 3).collect::<Vec<_>>());
            assert_eq!(batch.actions.len(), 4 * 4 * 2);
            from_start.push(batch);
            position = s.next(position);
        }
        // 25 batches of 4 over 7 × 6 samples is more than two epochs: each episode was read once per epoch.
        assert!(reads.load(Ordering::SeqCst) <= 3 * episodes + 2 * 2);
        let resume_at = from_start[13].position;
        let mut resumed = Prefetcher::start(
            Arc::clone(&s),
            loader(frames, Arc::new(AtomicUsize::new(0))),
            resume_at,
            1,
            1,
        );
        for expected in &from_start[13..] {
            assert_eq!(&resumed.next_batch().unwrap(), expected);
        }
    }

    #[test]
    fn a_dataset_smaller_than_a_batch_repeats_and_a_failed_read_is_an_error() {
        let s = stream(2, 5, 4, 9);
        let mut p = Prefetcher::start(
            Arc::clone(&s),
            loader(5, Arc::new(AtomicUsize::new(0))),
            LoaderPosition::default(),
            1,
            1,
        );
        let batch = p.next_batch().unwrap();
        assert_eq!(batch.size, 9);
        assert_eq!(s.batches_per_epoch(), 1);
        let failing: EpisodeLoader =
            Arc::new(|e| Err(TrainError::Loader(format!("episode {e} is unreadable"))));
        let mut p = Prefetcher::start(s, failing, LoaderPosition::default(), 1, 1);
        let message = p.next_batch().unwrap_err().to_string();
        assert!(message.contains("unreadable"), "{message}");
    }
}
