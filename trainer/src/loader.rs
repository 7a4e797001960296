//! Training samples and batches: (O_t, instruction, O_{t+n}, A_{t..t+K}, labels at t and t+n), shuffled
//! deterministically by (seed, epoch), prepared by background threads and delivered in order, so the batch
//! sequence depends only on the seed and the loader position, never on thread timing.

use std::collections::BTreeMap;
use std::sync::mpsc;
use std::sync::Arc;

use crate::shards::TrainEpisode;
use crate::tokenizer::tokenize;

pub const VOCAB: usize = 1024;
pub const MAX_TOKENS: usize = 16;

/// Where the loader is: checkpoints store it so a resumed run sees the same batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct LoaderPosition {
    pub epoch: u64,
    pub batch: u64,
}

/// One sample: episode and frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleRef {
    pub episode: usize,
    pub t: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub size: usize,
    /// `size × 3 × S × S` each.
    pub images_t: Vec<f32>,
    pub images_tn: Vec<f32>,
    /// `size × MAX_TOKENS`.
    pub tokens: Vec<u32>,
    /// `size × chunk × action_dim`.
    pub actions: Vec<f32>,
    /// `size × cells²`, when the shards have motion masks.
    pub mask_t: Option<Vec<f32>>,
    pub mask_tn: Option<Vec<f32>>,
    /// `size × DEPTH_CELLS²` and `size × semantic_dim` at t, when the shards have those labels.
    pub depth_t: Option<Vec<f32>>,
    pub semantics_t: Option<Vec<f32>>,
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

pub struct Dataset {
    pub episodes: Arc<Vec<TrainEpisode>>,
    pub samples: Vec<SampleRef>,
    pub gap: usize,
    pub chunk: usize,
}

impl Dataset {
    /// Every (episode, t) with t + gap inside the episode.
    pub fn new(episodes: Vec<TrainEpisode>, gap: usize, chunk: usize) -> Dataset {
        let samples = episodes
            .iter()
            .enumerate()
            .flat_map(|(e, ep)| {
                (0..ep.frames.saturating_sub(gap)).map(move |t| SampleRef { episode: e, t })
            })
            .collect();
        Dataset {
            episodes: Arc::new(episodes),
            samples,
            gap,
            chunk,
        }
    }

    pub fn batches_per_epoch(&self, batch_size: usize) -> u64 {
        (self.samples.len() / batch_size.max(1)).max(1) as u64
    }

    /// The samples of batch `position` (epochs wrap; a last partial batch is dropped).
    pub fn batch_refs(
        &self,
        position: LoaderPosition,
        batch_size: usize,
        seed: u64,
    ) -> Vec<SampleRef> {
        let order = permutation(self.samples.len(), seed, position.epoch);
        let start = position.batch as usize * batch_size;
        (start..start + batch_size)
            .map(|i| self.samples[order[i % order.len()]])
            .collect()
    }

    pub fn assemble(&self, refs: &[SampleRef], position: LoaderPosition) -> Batch {
        let first = &self.episodes[refs[0].episode];
        let (s, dim) = (first.image_size, first.action_dim);
        let plane = 3 * s * s;
        let has_mask = first.motion_mask.is_some();
        let cells = first.mask_cells * first.mask_cells;
        let mut batch = Batch {
            size: refs.len(),
            images_t: Vec::with_capacity(refs.len() * plane),
            images_tn: Vec::with_capacity(refs.len() * plane),
            tokens: Vec::with_capacity(refs.len() * MAX_TOKENS),
            actions: Vec::with_capacity(refs.len() * self.chunk * dim),
            mask_t: has_mask.then(Vec::new),
            mask_tn: has_mask.then(Vec::new),
            depth_t: first.depth.as_ref().map(|_| Vec::new()),
            semantics_t: first.semantics.as_ref().map(|_| Vec::new()),
            position,
        };
        let depth_n = crate::shards::DEPTH_CELLS * crate::shards::DEPTH_CELLS;
        let semantic_n = first.semantic_dim;
        for r in refs {
            let ep = &self.episodes[r.episode];
            let tn = r.t + self.gap;
            batch
                .images_t
                .extend_from_slice(&ep.images[r.t * plane..(r.t + 1) * plane]);
            batch
                .images_tn
                .extend_from_slice(&ep.images[tn * plane..(tn + 1) * plane]);
            batch
                .tokens
                .extend(tokenize(&ep.instruction, VOCAB, MAX_TOKENS));
            for k in 0..self.chunk {
                // Past the end of the episode the last action repeats (the robot holds still).
                let f = (r.t + k).min(ep.frames - 1);
                batch
                    .actions
                    .extend_from_slice(&ep.actions[f * dim..(f + 1) * dim]);
            }
            if let (Some(mask), Some(mt), Some(mtn)) = (
                &ep.motion_mask,
                batch.mask_t.as_mut(),
                batch.mask_tn.as_mut(),
            ) {
                mt.extend_from_slice(&mask[r.t * cells..(r.t + 1) * cells]);
                mtn.extend_from_slice(&mask[tn * cells..(tn + 1) * cells]);
            }
            if let (Some(depth), Some(out)) = (&ep.depth, batch.depth_t.as_mut()) {
                out.extend_from_slice(&depth[r.t * depth_n..(r.t + 1) * depth_n]);
            }
            if let (Some(semantics), Some(out)) = (&ep.semantics, batch.semantics_t.as_mut()) {
                out.extend_from_slice(&semantics[r.t * semantic_n..(r.t + 1) * semantic_n]);
            }
        }
        batch
    }
}

/// Batches from `start` on, prepared by `threads` background threads, delivered strictly in order.
pub struct Prefetcher {
    receiver: mpsc::Receiver<(u64, Batch)>,
    pending: BTreeMap<u64, Batch>,
    next: u64,
    _workers: Vec<std::thread::JoinHandle<()>>,
}

impl Prefetcher {
    pub fn start(
        dataset: Arc<Dataset>,
        start: LoaderPosition,
        batch_size: usize,
        seed: u64,
        threads: usize,
        depth: usize,
    ) -> Prefetcher {
        let threads = threads.max(1);
        let per_epoch = dataset.batches_per_epoch(batch_size);
        let first = start.epoch * per_epoch + start.batch;
        let (sender, receiver) = mpsc::sync_channel(depth.max(1) * threads);
        let workers = (0..threads as u64)
            .map(|w| {
                let (dataset, sender) = (Arc::clone(&dataset), sender.clone());
                std::thread::spawn(move || {
                    let mut n = first + w;
                    loop {
                        let position = LoaderPosition {
                            epoch: n / per_epoch,
                            batch: n % per_epoch,
                        };
                        let refs = dataset.batch_refs(position, batch_size, seed);
                        if sender.send((n, dataset.assemble(&refs, position))).is_err() {
                            return;
                        }
                        n += threads as u64;
                    }
                })
            })
            .collect();
        Prefetcher {
            receiver,
            pending: BTreeMap::new(),
            next: first,
            _workers: workers,
        }
    }

    /// The next batch in order, or `None` if the workers are gone.
    pub fn next_batch(&mut self) -> Option<Batch> {
        loop {
            if let Some(batch) = self.pending.remove(&self.next) {
                self.next += 1;
                return Some(batch);
            }
            let (n, batch) = self.receiver.recv().ok()?;
            self.pending.insert(n, batch);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(index: u32, frames: usize) -> TrainEpisode {
        TrainEpisode {
            index,
            key: format!("e{index}"),
            instruction: "open the drawer".into(),
            frames,
            images: (0..frames * 3 * 4 * 4).map(|v| v as f32).collect(),
            image_size: 4,
            actions: (0..frames * 7).map(|v| v as f32).collect(),
            action_dim: 7,
            motion_mask: Some(vec![0.0; frames * 4]),
            mask_cells: 2,
            motion_gap: Some(3),
            depth: None,
            semantics: None,
            semantic_dim: 0,
        }
    }

    #[test]
    fn permutations_are_seeded_and_complete() {
        let a = permutation(100, 7, 0);
        assert_eq!(a, permutation(100, 7, 0));
        assert_ne!(a, permutation(100, 7, 1));
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..100).collect::<Vec<_>>());
    }

    #[test]
    fn samples_chunks_and_prefetch_order_are_deterministic() {
        let dataset = Dataset::new(vec![episode(0, 10), episode(1, 6)], 3, 8);
        assert_eq!(dataset.samples.len(), 7 + 3);
        let refs = [SampleRef { episode: 1, t: 2 }];
        let batch = dataset.assemble(&refs, LoaderPosition::default());
        // Frames 2..8 of a 6-frame episode: frames 6 and 7 repeat the last action (frame 5).
        assert_eq!(
            &batch.actions[4 * 7..5 * 7],
            &dataset.episodes[1].actions[5 * 7..6 * 7]
        );
        assert_eq!(
            &batch.actions[7 * 7..8 * 7],
            &dataset.episodes[1].actions[5 * 7..6 * 7]
        );
        let dataset = Arc::new(dataset);
        let collect = |threads: usize, start: LoaderPosition| {
            let mut p = Prefetcher::start(Arc::clone(&dataset), start, 4, 9, threads, 2);
            (0..6).map(|_| p.next_batch().unwrap()).collect::<Vec<_>>()
        };
        let one = collect(1, LoaderPosition::default());
        assert_eq!(one, collect(3, LoaderPosition::default()));
        // Starting at a saved position continues the same sequence.
        let resumed = collect(2, one[3].position);
        assert_eq!(resumed[..3], one[3..]);
    }
}
