//! `prep run`: ingest → preprocessing (WGSL) → the registry's stages (motion; depth and semantics when their
//! weights are there) → Parquet shards + shard manifest + data card. Per episode, stage outputs are cached by
//! content key; per shard, a file whose key is unchanged is kept; so a rerun after a crash recomputes only
//! what is missing, and a finished run rerun writes nothing new.

mod card_input;
mod episode_task;
mod options;
mod parallel;
pub(crate) mod planned;
mod progress;
mod shard_task;
mod stage_set;
mod statistics;
mod throughput;

use deltavla_kernels::{Engine, GpuDevice};

use crate::card::Quarantined;
use crate::dag::StageContext;
use crate::error::{PipelineError, Result};
use crate::plan::{shard_count, shard_file, shard_of};
use crate::sample::{write_embedded_sample, SampleSpec};
use crate::sources::{self, EpisodeRef, Opened};

pub(crate) use card_input::{write_card, CardParts};
use episode_task::{EpisodeTask, Labelled};
#[cfg(test)]
pub(crate) use options::sample_options;
pub use options::{EngineChoice, ModelBackend, OnError, RunOptions, RunReport};
use progress::Progress;
pub(crate) use shard_task::remove_unlisted;
use shard_task::ShardTask;
use statistics::Summary;
pub(crate) use statistics::SummaryTotals;

/// Runs the whole job.
pub fn run(options: &RunOptions) -> Result<RunReport> {
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(|e| PipelineError::io(out, e))?;
    // A run killed mid-write left temporaries beside the files it was writing; nothing reads them.
    for dir in [out.clone(), out.join("shards"), out.join("thumbnails")] {
        let swept = deltavla_core::atomic::sweep_stale_temporaries(&dir)
            .map_err(|e| PipelineError::io(&dir, e))?;
        if swept > 0 {
            tracing::info!(
                "removed {swept} temporary file(s) a killed run left in {}",
                dir.display()
            );
        }
    }
    let gpu = match options.engine {
        EngineChoice::Wgpu => Some(GpuDevice::open(&options.device)?),
        EngineChoice::Cpu => None,
    };
    let engine = gpu.as_ref().map_or(Engine::CpuReference, Engine::Wgpu);
    let input = Input::open(options)?;
    tracing::info!("{} episodes from {}", input.refs.len(), input.description);
    tracing::info!("engine {}", engine.name());
    let stages = stage_set::plan_stages(options, gpu.as_ref())?;
    let (shards, assignment) = input.assign_shards(options.episodes_per_shard);
    let names: Vec<&str> = stages.stages.iter().map(|s| s.name()).collect();
    let progress = Progress::new(options.progress, input.refs.len(), &names, shards);
    let task = EpisodeTask::new(out, &stages, StageContext { engine }, &progress);
    let mut writer = ShardTask::new(out, &stages, engine);
    let mut summary = Summary::new(out, &options.motion);
    let mut quarantined = Vec::new();
    for (shard, members) in assignment.iter().enumerate() {
        let results = parallel::map_in_order(options.jobs, members, |&(index, s, r)| {
            (r, task.run(&input.sources[s], r, index))
        });
        let good = sort_out(results, options.on_error, &mut quarantined)
            .inspect_err(|_| progress.clear())?;
        if !good.is_empty() {
            summary.add_all(&good)?;
            writer.write(shard_file(shard, shards), &good)?;
            progress.shards.inc(1);
        }
    }
    progress.clear();
    let report = RunReport {
        episodes: summary.totals.episodes,
        frames: summary.totals.frames,
        shards_written: writer.written,
        shards_unchanged: writer.unchanged,
        stage_runs_computed: task.computed(),
        stage_runs_cached: task.cached(),
        quarantined: quarantined.len(),
    };
    let (manifest, layout) = writer.finish()?;
    let throughput = task
        .throughput
        .to_json(&stages, &engine.name(), options.jobs.max(1));
    throughput::log(&throughput);
    let parts = card_input::card_parts(options, &input, engine, &stages, &layout)?;
    card_input::write_card(
        out,
        &parts,
        &summary.totals,
        &manifest,
        quarantined,
        None,
        throughput,
    )?;
    Ok(report)
}

/// An episode of a shard: its index in the shards, its source (a position in `Input::sources`), where it is.
type Member<'a> = (u32, usize, &'a EpisodeRef);

/// The run's sources and their episodes, in a stable order.
struct Input {
    sources: Vec<Opened>,
    /// (source, episode) in listing order; the position is the episode's index in the shards.
    refs: Vec<(usize, EpisodeRef)>,
    description: String,
    /// The format of each source (`sources::FORMATS` names), in order.
    formats: Vec<&'static str>,
    /// The embedded sample (no `--source`).
    synthetic: bool,
}

impl Input {
    fn open(options: &RunOptions) -> Result<Input> {
        let (opened, synthetic) = match &options.source {
            Some(path) => (
                vec![sources::open_as(
                    path,
                    options.format.as_deref(),
                    &options.roles,
                )?],
                false,
            ),
            None => {
                let dir = options.out.join("embedded-sample");
                let (lerobot, hdf5) = write_embedded_sample(&dir, &SampleSpec::default())?;
                (vec![sources::open(&lerobot)?, sources::open(&hdf5)?], true)
            }
        };
        let formats: Vec<&'static str> = opened.iter().map(|s| s.format).collect();
        let sources = opened;
        let mut refs = Vec::new();
        for (s, source) in sources.iter().enumerate() {
            refs.extend(source.episodes()?.into_iter().map(|r| (s, r)));
        }
        if refs.is_empty() {
            return Err(PipelineError::Other("the source has no episodes".into()));
        }
        let description = sources
            .iter()
            .map(|s| s.describe())
            .collect::<Vec<_>>()
            .join("; ");
        Ok(Input {
            sources,
            refs,
            description,
            formats,
            synthetic,
        })
    }

    /// The shard count and each shard's (episode index, source, episode). Which shard an episode goes to
    /// depends only on its key and the shard count, never on threads or workers.
    fn assign_shards(&self, per_shard: usize) -> (usize, Vec<Vec<Member<'_>>>) {
        let shards = shard_count(self.refs.len(), per_shard);
        let mut assignment = vec![Vec::new(); shards];
        for (index, (s, r)) in self.refs.iter().enumerate() {
            assignment[shard_of(&r.key, shards)].push((index as u32, *s, r));
        }
        (shards, assignment)
    }
}

/// The labelled episodes of one shard, sorted by index; a bad episode is quarantined under
/// `--on-error skip` (when the error is about that episode) and stops the run otherwise.
fn sort_out(
    results: Vec<(&EpisodeRef, Result<Labelled>)>,
    on_error: OnError,
    quarantined: &mut Vec<Quarantined>,
) -> Result<Vec<Labelled>> {
    let mut good = Vec::with_capacity(results.len());
    for (r, result) in results {
        match result {
            Ok(labelled) => good.push(labelled),
            Err(err) if on_error == OnError::Skip && err.is_episode_input_error() => {
                tracing::warn!("quarantined {}: {err}", r.key);
                quarantined.push(Quarantined {
                    key: r.key.clone(),
                    path: r.path.display().to_string(),
                    error: err.to_string(),
                });
            }
            Err(err) => return Err(err),
        }
    }
    good.sort_by_key(|l| l.episode.index);
    Ok(good)
}
