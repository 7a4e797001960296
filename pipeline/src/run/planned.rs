//! The halves of `prep run` that a sealed plan splits across processes: [`scan`] lists and hashes every
//! episode once (`prep plan`), and [`run_shards`] computes chosen shards of a plan (a worker's slice),
//! handing each finished shard — its file entry, its part of the card, its quarantined episodes — to the
//! caller, which records its completion. The same episode task, shard writer and summary as a plain run.

use std::collections::BTreeMap;

use deltavla_core::ShardEntry;
use deltavla_kernels::{Engine, GpuDevice};

use crate::card::Quarantined;
use crate::dag::{episode_content_hash, StageContext};
use crate::error::{PipelineError, Result};

use super::card_input::{card_parts, CardParts};
use super::episode_task::EpisodeTask;
use super::progress::Progress;
use super::shard_task::ShardTask;
use super::statistics::{Summary, SummaryTotals};
use super::{parallel, sort_out, stage_set, EngineChoice, Input, RunOptions};

/// One episode as the plan records it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScannedEpisode {
    pub index: u32,
    pub key: String,
    /// The file it is read from.
    pub path: String,
    /// `dag::episode_content_hash` of the loaded episode: a worker refuses an episode that changed.
    pub content_sha256: String,
    pub frames: usize,
}

/// What `prep plan` learns from the sources and the stage set.
pub struct Scan {
    pub episodes: Vec<ScannedEpisode>,
    /// Every stage that will run: name, version, parameters and provenance (weights and their SHA-256).
    pub stages: serde_json::Value,
}

/// A shard of a plan to compute: its index, file and episodes (indices in the listing).
#[derive(Debug, Clone)]
pub struct ShardToRun {
    pub shard: usize,
    pub file: String,
    pub episodes: Vec<u32>,
}

/// A computed shard, for its completion record.
pub struct ShardOutcome {
    pub shard: usize,
    pub entry: ShardEntry,
    pub totals: SummaryTotals,
    pub quarantined: Vec<Quarantined>,
    pub card: CardParts,
    pub throughput: serde_json::Value,
}

fn engine_of(gpu: Option<&GpuDevice>) -> Engine<'_> {
    gpu.map_or(Engine::CpuReference, Engine::Wgpu)
}

fn open_gpu(options: &RunOptions) -> Result<Option<GpuDevice>> {
    Ok(match options.engine {
        EngineChoice::Wgpu => Some(GpuDevice::open(&options.device)?),
        EngineChoice::Cpu => None,
    })
}

/// The stages of a stage set as the plan seals them.
fn stage_fingerprint(stages: &crate::stages::StageSet) -> serde_json::Value {
    stages
        .stages
        .iter()
        .map(|stage| {
            serde_json::json!({
                "name": stage.name(),
                "version": stage.version(),
                "params": stage.params(),
                "provenance": stage.provenance(),
            })
        })
        .collect()
}

/// Lists every episode of the sources, loads each once for its content hash and frame count, and
/// describes the stage set the options build.
pub fn scan(options: &RunOptions) -> Result<Scan> {
    let gpu = open_gpu(options)?;
    let stages = stage_set::plan_stages(options, gpu.as_ref())?;
    let input = Input::open(options)?;
    let items: Vec<(u32, usize, &crate::sources::EpisodeRef)> = input
        .refs
        .iter()
        .enumerate()
        .map(|(i, (s, r))| (i as u32, *s, r))
        .collect();
    let hashed = parallel::map_in_order(options.jobs, &items, |&(index, s, r)| {
        input.sources[s].load(r, index).map(|episode| {
            (
                r.key.clone(),
                r.path.display().to_string(),
                episode_content_hash(&episode),
                episode.frames,
            )
        })
    });
    let mut episodes = Vec::with_capacity(hashed.len());
    for (index, result) in hashed.into_iter().enumerate() {
        let (key, path, content_sha256, frames) = result?;
        episodes.push(ScannedEpisode {
            index: index as u32,
            key,
            path,
            content_sha256,
            frames,
        });
    }
    Ok(Scan {
        episodes,
        stages: stage_fingerprint(&stages),
    })
}

/// Computes `shards` of a plan whose episodes are `planned` and whose stages are `sealed_stages`, calling
/// `commit` with each finished shard in order. The sources must still list the planned episodes with the
/// planned content, and the options must build the sealed stage set: anything else is an error naming
/// what changed.
pub fn run_shards(
    options: &RunOptions,
    planned: &[ScannedEpisode],
    sealed_stages: &serde_json::Value,
    shards: &[ShardToRun],
    mut commit: impl FnMut(ShardOutcome) -> Result<()>,
) -> Result<()> {
    let out = &options.out;
    std::fs::create_dir_all(out.join("shards")).map_err(|e| PipelineError::io(out, e))?;
    let gpu = open_gpu(options)?;
    let engine = engine_of(gpu.as_ref());
    let stages = stage_set::plan_stages(options, gpu.as_ref())?;
    if &stage_fingerprint(&stages) != sealed_stages {
        return Err(PipelineError::Other(
            "the stages these options and weights build are not the plan's (a weights file or a stage version changed since `prep plan`); make a new plan".into(),
        ));
    }
    let input = Input::open(options)?;
    let listed: BTreeMap<u32, (usize, &crate::sources::EpisodeRef)> = input
        .refs
        .iter()
        .enumerate()
        .map(|(i, (s, r))| (i as u32, (*s, r)))
        .collect();
    let names: Vec<&str> = stages.stages.iter().map(|s| s.name()).collect();
    let episodes: usize = shards.iter().map(|s| s.episodes.len()).sum();
    let progress = Progress::new(options.progress, episodes, &names, shards.len());
    let task = EpisodeTask::new(out, &stages, StageContext { engine }, &progress);
    let mut writer = ShardTask::new(out, &stages, engine);
    for shard in shards {
        let mut members = Vec::with_capacity(shard.episodes.len());
        for &index in &shard.episodes {
            let expected = planned.get(index as usize);
            match (listed.get(&index), expected) {
                (Some(&(s, r)), Some(p)) if r.key == p.key => members.push((index, s, r, p)),
                _ => {
                    return Err(PipelineError::Other(format!(
                        "episode {index} of the plan ({}) is not where the plan found it: the source changed since `prep plan`",
                        expected.map_or("?", |p| p.key.as_str())
                    )))
                }
            }
        }
        let results = parallel::map_in_order(options.jobs, &members, |&(index, s, r, p)| {
            let labelled = task.run(&input.sources[s], r, index).and_then(|l| {
                if l.content_hash == p.content_sha256 {
                    Ok(l)
                } else {
                    Err(PipelineError::input(
                        &r.path,
                        Some(&r.key),
                        "its content changed since `prep plan` (another content hash); make a new plan",
                    ))
                }
            });
            (r, labelled)
        });
        let mut quarantined = Vec::new();
        let good = sort_out(results, options.on_error, &mut quarantined)
            .inspect_err(|_| progress.clear())?;
        if good.is_empty() {
            return Err(PipelineError::Other(format!(
                "every episode of {} was quarantined; nothing to write",
                shard.file
            )));
        }
        let mut summary = Summary::new(out, &options.motion);
        summary.add_all(&good)?;
        writer.write(shard.file.clone(), &good)?;
        let (entry, layout) = writer.last().ok_or_else(|| {
            PipelineError::Other(format!("{}: the writer recorded no entry", shard.file))
        })?;
        let card = card_parts(options, &input, engine, &stages, layout)?;
        progress.shards.inc(1);
        commit(ShardOutcome {
            shard: shard.shard,
            entry: entry.clone(),
            totals: summary.totals,
            quarantined,
            card,
            throughput: task
                .throughput
                .to_json(&stages, &engine.name(), options.jobs.max(1)),
        })?;
    }
    progress.clear();
    Ok(())
}
