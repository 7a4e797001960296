//! The per-episode task: load the episode from its source, then run every stage in order, each from the
//! cache when its key is there. A stage's key covers the episode's content, the stage itself and the keys of
//! the stages it reads.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use crate::dag::{self, episode_content_hash, Cache, Stage, StageContext, StageOutput, Upstream};
use crate::episode::Episode;
use crate::error::{PipelineError, Result};
use crate::sources::{EpisodeRef, Opened};
use crate::stages::StageSet;

use super::progress::Progress;
use super::throughput::{Throughput, INGEST};

/// One episode with every stage's output.
pub(super) struct Labelled {
    pub(super) episode: Episode,
    pub(super) content_hash: String,
    /// Per stage, in stage order: its cache key and its output.
    pub(super) keys: Vec<String>,
    pub(super) outputs: Vec<StageOutput>,
}

impl Labelled {
    /// The first stage output holding column `name`.
    pub(super) fn column(&self, name: &str) -> Option<&StageOutput> {
        self.outputs.iter().find(|o| o.column(name).is_some())
    }
}

/// What every episode's task shares.
pub(super) struct EpisodeTask<'a> {
    cache: Cache,
    stages: &'a StageSet,
    /// Per stage, where its stage inputs sit in `stages`.
    upstream: Vec<Vec<usize>>,
    context: StageContext<'a>,
    progress: &'a Progress,
    computed: AtomicUsize,
    cached: AtomicUsize,
    pub(super) throughput: Throughput,
}

impl<'a> EpisodeTask<'a> {
    pub(super) fn new(
        out: &Path,
        stages: &'a StageSet,
        context: StageContext<'a>,
        progress: &'a Progress,
    ) -> Self {
        EpisodeTask {
            cache: Cache::new(out),
            stages,
            upstream: stages.upstream_indices(),
            context,
            progress,
            computed: AtomicUsize::new(0),
            cached: AtomicUsize::new(0),
            throughput: Throughput::new(stages.stages.len()),
        }
    }

    /// Stage runs computed so far.
    pub(super) fn computed(&self) -> usize {
        self.computed.load(Ordering::Relaxed)
    }

    /// Stage runs read from the cache so far.
    pub(super) fn cached(&self) -> usize {
        self.cached.load(Ordering::Relaxed)
    }

    pub(super) fn run(
        &self,
        source: &Opened,
        episode_ref: &EpisodeRef,
        index: u32,
    ) -> Result<Labelled> {
        let started = Instant::now();
        let episode = source
            .load(episode_ref, index)
            .map_err(|e| name_episode(e, episode_ref))?;
        self.throughput
            .computed(INGEST, episode.frames, started.elapsed());
        self.progress.ingest.add(episode.frames);
        let content_hash = episode_content_hash(&episode);
        let mut keys: Vec<String> = Vec::with_capacity(self.stages.stages.len());
        let mut outputs: Vec<StageOutput> = Vec::with_capacity(self.stages.stages.len());
        for (s, stage) in self.stages.stages.iter().enumerate() {
            let upstream_keys: Vec<&str> =
                self.upstream[s].iter().map(|&u| keys[u].as_str()).collect();
            let key = dag::stage_key(stage.as_ref(), &content_hash, &upstream_keys);
            let upstream = Upstream::new(
                self.upstream[s]
                    .iter()
                    .map(|&u| (self.stages.stages[u].name(), &outputs[u]))
                    .collect(),
            );
            let started = Instant::now();
            let (output, computed) = dag::run_cached(
                &self.cache,
                stage.as_ref(),
                &key,
                &self.context,
                &episode,
                &upstream,
            )
            .map_err(|e| name_stage_error(e, stage.as_ref(), &episode))?;
            let counter = if computed {
                self.throughput
                    .computed(s + 1, episode.frames, started.elapsed());
                &self.computed
            } else {
                self.throughput.cached(s + 1, episode.frames);
                &self.cached
            };
            counter.fetch_add(1, Ordering::Relaxed);
            self.progress.stages[s].add(episode.frames);
            drop(upstream);
            keys.push(key);
            outputs.push(output);
        }
        Ok(Labelled {
            episode,
            content_hash,
            keys,
            outputs,
        })
    }
}

/// A kernel that fails on an episode's data is that episode's problem: name it, so `--on-error skip` can
/// quarantine it.
fn name_stage_error(error: PipelineError, stage: &dyn Stage, episode: &Episode) -> PipelineError {
    match error {
        PipelineError::Kernel(k) => PipelineError::input(
            &episode.source_path,
            Some(&episode.key),
            format!("{} stage: {k}", stage.name()),
        ),
        other => other,
    }
}

/// Errors about an episode's own file carry the episode's key, so `--on-error skip` can quarantine it.
fn name_episode(error: PipelineError, episode_ref: &EpisodeRef) -> PipelineError {
    match error {
        PipelineError::Input {
            path,
            episode: None,
            reason,
        } if path == episode_ref.path => PipelineError::Input {
            path,
            episode: Some(episode_ref.key.clone()),
            reason,
        },
        other => other,
    }
}
