//! `prep run`: ingest → preprocessing (WGSL) → motion → (depth, semantics when available) → Parquet shards
//! + shard manifest + data card. Per episode, stage outputs are cached by content key; per shard, a file
//! whose key is unchanged is kept; so a rerun after a crash recomputes only what is missing, and a finished
//! run rerun writes nothing new.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use deltavla_kernels::tracking::LucasKanade;
use deltavla_kernels::{Engine, GpuDevice};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use crate::card::{self, CardInput, MotionStatistics, Quarantined, StageRecord};
use crate::dag::{self, episode_content_hash, Cache, Stage, StageContext, StageOutput};
use crate::episode::{Episode, MAIN_CAMERA};
use crate::error::{PipelineError, Result};
use crate::hashing::{sha256_hex, KeyHasher};
use crate::orientation::CANONICAL_ORIENTATION;
use crate::plan::{shard_count, shard_file, shard_of};
use crate::sample::{write_embedded_sample, SampleSpec};
use crate::shards::manifest::{ShardEntry, ShardManifest};
use crate::shards::{Provenance, ShardInput, ShardLayout, SCHEMA_VERSION};
use crate::sources::{self, EpisodeRef, Source};
use crate::stages::depth::DepthStage;
use crate::stages::motion::{MotionParams, MotionStage, PointTracker, MASK, VISIBLE};
use crate::stages::semantics::{SemanticsParams, SemanticsStage};
use crate::stages::unavailable_stages;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnError {
    /// Stop at the first bad episode with an error naming it (the default).
    Fail,
    /// Quarantine bad episodes, record them in the data card, and go on.
    Skip,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EngineChoice {
    /// The WGSL kernels on the chosen wgpu device.
    Wgpu,
    /// The plain-Rust CPU references (slow; bit-reproducible across machines).
    Cpu,
}

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub source: Option<PathBuf>,
    pub weights: Option<PathBuf>,
    pub out: PathBuf,
    pub jobs: usize,
    pub engine: EngineChoice,
    pub device: deltavla_kernels::DeviceOptions,
    pub on_error: OnError,
    pub episodes_per_shard: usize,
    pub motion: MotionParams,
    pub semantics: SemanticsParams,
    pub progress: bool,
}

/// What a run did, for the command's summary and for tests.
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    pub episodes: usize,
    pub frames: usize,
    pub shards_written: usize,
    pub shards_unchanged: usize,
    pub stage_runs_computed: usize,
    pub stage_runs_cached: usize,
    pub quarantined: usize,
}

struct Loaded {
    episode: Episode,
    content_hash: String,
    motion: StageOutput,
    /// Outputs of the model-label stages (depth), in `model_stages` order.
    labels: Vec<StageOutput>,
}

const MOTION_LICENCE: &str = "Apache-2.0 (deltavla's own tracker; no model weights)";

/// Runs the whole job.
pub fn run(options: &RunOptions) -> Result<RunReport> {
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(|e| PipelineError::io(out, e))?;
    let gpu = match options.engine {
        EngineChoice::Wgpu => Some(GpuDevice::open(&options.device)?),
        EngineChoice::Cpu => None,
    };
    let engine = match &gpu {
        Some(gpu) => Engine::Wgpu(gpu),
        None => Engine::CpuReference,
    };
    let (sources, synthetic) = open_sources(options)?;
    let mut refs: Vec<(usize, EpisodeRef)> = Vec::new();
    for (s, source) in sources.iter().enumerate() {
        refs.extend(source.episodes()?.into_iter().map(|r| (s, r)));
    }
    if refs.is_empty() {
        return Err(PipelineError::Other("the source has no episodes".into()));
    }
    let source_description = sources
        .iter()
        .map(|s| s.describe())
        .collect::<Vec<_>>()
        .join("; ");
    eprintln!("prep: {} episodes from {source_description}", refs.len());
    eprintln!("prep: engine {}", engine.name());

    let motion = MotionStage {
        params: options.motion.clone(),
        tracker: LucasKanade::default(),
    };
    let (model_device, model_device_name) = model_device(gpu.as_ref());
    let depth = match &options.weights {
        Some(dir) => DepthStage::from_weights_dir(dir, model_device.clone(), &model_device_name)?,
        None => None,
    };
    if let Some(depth) = &depth {
        eprintln!("prep: depth stage: {}", depth.producer());
        if depth.random_test_weights() {
            eprintln!(
                "prep: warning: the depth column comes from RANDOM TEST WEIGHTS and is not a label"
            );
        }
    }
    let semantics = match &options.weights {
        Some(dir) => SemanticsStage::from_weights_dir(
            dir,
            model_device,
            &model_device_name,
            options.semantics,
        )?,
        None => None,
    };
    if let Some(semantics) = &semantics {
        eprintln!(
            "prep: semantics stage: {} ({} bytes per frame before compression)",
            semantics.producer(),
            semantics.bytes_per_frame()
        );
        if semantics.random_test_weights() {
            eprintln!("prep: warning: the semantics column comes from RANDOM TEST WEIGHTS and is not a label");
        }
    }
    let provenance_of = |stage: &dyn Stage, producer: String, licence: &str| Provenance {
        stage: stage.name().to_string(),
        stage_version: stage.version(),
        producer,
        weights_sha256: stage.weights_sha256(),
        licence: licence.to_string(),
        params: stage.params(),
    };
    let mut model_stages: Vec<(&dyn Stage, Provenance)> = Vec::new();
    if let Some(d) = &depth {
        model_stages.push((d, provenance_of(d, d.producer(), d.licence())));
    }
    if let Some(s) = &semantics {
        model_stages.push((s, provenance_of(s, s.producer(), s.licence())));
    }
    let model_stage_refs: Vec<&dyn Stage> = model_stages.iter().map(|(s, _)| *s).collect();
    let shards = shard_count(refs.len(), options.episodes_per_shard);
    let mut assignment: Vec<Vec<(u32, usize, EpisodeRef)>> = vec![Vec::new(); shards];
    for (index, (s, r)) in refs.into_iter().enumerate() {
        assignment[shard_of(&r.key, shards)].push((index as u32, s, r));
    }

    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(options.jobs.max(1))
        .build()
        .map_err(|e| PipelineError::Other(format!("thread pool: {e}")))?;
    let cache = Cache::new(out);
    let context = StageContext { engine };
    let old_manifest = ShardManifest::load(out).ok();
    let progress = Progress::new(options.progress, &assignment, shards);
    let computed = AtomicUsize::new(0);
    let cached = AtomicUsize::new(0);

    let mut report = RunReport::default();
    let mut entries = Vec::new();
    let mut quarantined = Vec::new();
    let mut statistics = MotionStatistics::default();
    let mut thumbnails = Vec::new();
    let mut layout: Option<ShardLayout> = None;
    let mut content_hashes: Vec<(u32, String)> = Vec::new();
    let provenance = Provenance {
        stage: motion.name().to_string(),
        stage_version: motion.version(),
        producer: motion.tracker.name(),
        weights_sha256: None,
        licence: MOTION_LICENCE.to_string(),
        params: motion.params(),
    };

    for (shard, members) in assignment.iter().enumerate() {
        if members.is_empty() {
            continue;
        }
        let loaded: Vec<(u32, &EpisodeRef, Result<Loaded>)> = pool.install(|| {
            members
                .par_iter()
                .map(|(index, s, r)| {
                    let result = load_and_label(
                        sources[*s].as_ref(),
                        r,
                        *index,
                        &cache,
                        &motion,
                        &model_stage_refs,
                        &context,
                        &computed,
                        &cached,
                        &progress,
                    );
                    (*index, r, result)
                })
                .collect()
        });
        let mut good: Vec<Loaded> = Vec::new();
        for (_, r, result) in loaded {
            match result {
                Ok(l) => good.push(l),
                Err(err) if options.on_error == OnError::Skip && err.is_episode_input_error() => {
                    eprintln!("prep: quarantined {}: {err}", r.key);
                    quarantined.push(Quarantined {
                        key: r.key.clone(),
                        path: r.path.display().to_string(),
                        error: err.to_string(),
                    });
                }
                Err(err) => {
                    progress.abandon();
                    return Err(err);
                }
            }
        }
        good.sort_by_key(|l| l.episode.index);
        if good.is_empty() {
            continue;
        }
        let layout = layout.get_or_insert_with(|| ShardLayout {
            cameras: good[0]
                .episode
                .cameras
                .iter()
                .map(|c| c.name.clone())
                .collect(),
            state_dim: good[0].episode.state_dim,
            action_dim: good[0].episode.action_dim,
            label_columns: motion
                .columns()
                .into_iter()
                .map(|c| (c, provenance.clone()))
                .chain(model_stages.iter().flat_map(|(stage, provenance)| {
                    stage
                        .columns_for(&good[0].episode)
                        .into_iter()
                        .map(|c| (c, provenance.clone()))
                }))
                .collect(),
            orientation: CANONICAL_ORIENTATION.to_string(),
            engine: match engine {
                Engine::CpuReference => "cpu-reference".into(),
                Engine::Wgpu(_) => "wgpu".into(),
            },
        });
        let file = shard_file(shard, shards);
        let key = shard_key(layout, &good, &motion, &model_stage_refs);
        for l in &good {
            content_hashes.push((l.episode.index, l.content_hash.clone()));
            report.frames += l.episode.frames;
            accumulate(&mut statistics, l, &motion.params);
            if thumbnails.len() < 4 {
                thumbnails.push(write_thumbnail(out, l, &motion.params)?);
            }
        }
        report.episodes += good.len();
        let path = out.join(&file);
        let unchanged = old_manifest
            .as_ref()
            .and_then(|m| m.shards.iter().find(|e| e.file == file && e.key == key))
            .filter(|e| {
                std::fs::read(&path)
                    .map(|b| sha256_hex(&b) == e.sha256)
                    .unwrap_or(false)
            })
            .cloned();
        let entry = match unchanged {
            Some(entry) => {
                report.shards_unchanged += 1;
                entry
            }
            None => {
                let input = ShardInput {
                    episodes: good
                        .iter()
                        .map(|l| {
                            let mut outputs = vec![&l.motion];
                            outputs.extend(l.labels.iter());
                            (&l.episode, outputs)
                        })
                        .collect(),
                };
                let (bytes, column_sha256, rows) = layout.write(&input)?;
                crate::atomic::write_atomic(&path, &bytes)?;
                report.shards_written += 1;
                ShardEntry {
                    file: file.clone(),
                    sha256: sha256_hex(&bytes),
                    rows,
                    episodes: good.iter().map(|l| l.episode.index).collect(),
                    key,
                    column_sha256,
                }
            }
        };
        entries.push(entry);
        progress.shards.inc(1);
    }
    progress.finish();
    let Some(layout) = layout else {
        return Err(PipelineError::Other(
            "every episode was quarantined; nothing to write".into(),
        ));
    };
    remove_stale_shards(out, &entries)?;
    let manifest = ShardManifest {
        schema_version: SCHEMA_VERSION,
        shards: entries,
    };
    manifest.store(out)?;

    content_hashes.sort();
    let mut source_hash = KeyHasher::new("deltavla.source.v1");
    for (index, hash) in &content_hashes {
        source_hash.field(&index.to_le_bytes()).str(hash);
    }
    let mut stages = vec![
        StageRecord {
            name: "ingest".into(),
            status: "ran".into(),
            version: Some(1),
            inputs: vec!["source files".into()],
            outputs: vec!["episodes (frames per camera, state, actions, instruction)".into()],
            params: serde_json::json!({"orientation": CANONICAL_ORIENTATION, "validation": "frame counts, sizes, finite actions/state, non-empty instruction"}),
            reason: None,
        },
        StageRecord {
            name: motion.name().into(),
            status: "ran".into(),
            version: Some(motion.version()),
            inputs: motion.inputs().into_iter().map(String::from).collect(),
            outputs: motion
                .columns()
                .iter()
                .map(|c| c.name.to_string())
                .collect(),
            params: motion.params(),
            reason: None,
        },
    ];
    for (stage, _) in &model_stages {
        stages.push(StageRecord {
            name: stage.name().into(),
            status: "ran".into(),
            version: Some(stage.version()),
            inputs: stage.inputs().into_iter().map(String::from).collect(),
            outputs: stage.columns().iter().map(|c| c.name.to_string()).collect(),
            params: stage.params(),
            reason: None,
        });
    }
    for skipped in unavailable_stages(
        options.weights.as_deref(),
        depth.is_some(),
        semantics.is_some(),
    ) {
        eprintln!("prep: stage {} skipped: {}", skipped.name, skipped.reason);
        stages.push(StageRecord {
            name: skipped.name.into(),
            status: "skipped".into(),
            version: None,
            inputs: Vec::new(),
            outputs: Vec::new(),
            params: serde_json::Value::Null,
            reason: Some(skipped.reason),
        });
    }
    let schema = layout.schema();
    let columns: serde_json::Value = schema
        .metadata()
        .get("deltavla.label_columns")
        .and_then(|text| serde_json::from_str(text).ok())
        .unwrap_or_default();
    let card = card::card_json(&CardInput {
        dataset: "libero",
        synthetic,
        source_description: if synthetic {
            "embedded synthetic LIBERO-like sample (deltavla), read back through the LeRobot v2 and LIBERO HDF5 readers".into()
        } else {
            source_description
        },
        source_content_sha256: source_hash.finish(),
        orientation: CANONICAL_ORIENTATION,
        engine: engine.name(),
        episodes: report.episodes,
        frames: report.frames,
        stages,
        columns,
        statistics: statistics.to_json(),
        manifest: &manifest,
        quarantined: quarantined.clone(),
        thumbnails,
    });
    card::write_card(out, &card)?;
    report.stage_runs_computed = computed.into_inner();
    report.stage_runs_cached = cached.into_inner();
    report.quarantined = quarantined.len();
    Ok(report)
}

fn open_sources(options: &RunOptions) -> Result<(Vec<Box<dyn Source>>, bool)> {
    match &options.source {
        Some(path) => Ok((vec![sources::open(path)?], false)),
        None => {
            let dir = options.out.join("embedded-sample");
            let (lerobot, hdf5) = write_embedded_sample(&dir, &SampleSpec::default())?;
            Ok((vec![sources::open(&lerobot)?, sources::open(&hdf5)?], true))
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn load_and_label(
    source: &dyn Source,
    episode_ref: &EpisodeRef,
    index: u32,
    cache: &Cache,
    motion: &dyn Stage,
    model_stages: &[&dyn Stage],
    context: &StageContext<'_>,
    computed: &AtomicUsize,
    cached: &AtomicUsize,
    progress: &Progress,
) -> Result<Loaded> {
    let episode = source
        .load(episode_ref, index)
        .map_err(|e| name_episode(e, episode_ref))?;
    progress.ingest.add(episode.frames);
    let content_hash = episode_content_hash(&episode);
    let (motion_output, was_computed) =
        dag::run_cached(cache, motion, context, &episode, &content_hash).map_err(|e| match e {
            PipelineError::Kernel(k) => PipelineError::input(
                &episode.source_path,
                Some(&episode.key),
                format!("motion stage: {k}"),
            ),
            other => other,
        })?;
    progress.motion.add(episode.frames);
    let count = |was_computed: bool| {
        if was_computed {
            computed.fetch_add(1, Ordering::Relaxed);
        } else {
            cached.fetch_add(1, Ordering::Relaxed);
        }
    };
    count(was_computed);
    let mut labels = Vec::with_capacity(model_stages.len());
    for stage in model_stages {
        let (output, was_computed) =
            dag::run_cached(cache, *stage, context, &episode, &content_hash).map_err(
                |e| match e {
                    PipelineError::Kernel(k) => PipelineError::input(
                        &episode.source_path,
                        Some(&episode.key),
                        format!("{} stage: {k}", stage.name()),
                    ),
                    other => other,
                },
            )?;
        count(was_computed);
        labels.push(output);
    }
    Ok(Loaded {
        episode,
        content_hash,
        motion: motion_output,
        labels,
    })
}

/// The Burn device the label models run on: the wgpu device when the engine is wgpu on a real GPU,
/// otherwise Burn's CPU backend (lavapipe is for correctness checks, and far slower than the CPU backend).
fn model_device(gpu: Option<&GpuDevice>) -> (burn::tensor::Device, String) {
    match gpu {
        Some(gpu) if gpu.adapter.device_type != deltavla_kernels::wgpu::DeviceType::Cpu => (
            burn::tensor::Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
            format!("burn-wgpu ({})", gpu.adapter.name),
        ),
        _ => (burn::tensor::Device::flex(), "burn-flex (CPU)".to_string()),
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

/// A shard's key: its schema, its episodes (index, key, content) and the stage keys that made its columns.
fn shard_key(
    layout: &ShardLayout,
    episodes: &[Loaded],
    motion: &dyn Stage,
    model_stages: &[&dyn Stage],
) -> String {
    let mut h = KeyHasher::new("deltavla.shard.v1");
    h.str(&format!("{:?}", layout.schema()));
    for l in episodes {
        h.field(&l.episode.index.to_le_bytes())
            .str(&l.episode.key)
            .str(&l.content_hash)
            .str(&dag::stage_key(motion, &l.content_hash));
        for stage in model_stages {
            h.str(&dag::stage_key(*stage, &l.content_hash));
        }
    }
    h.finish()
}

fn accumulate(statistics: &mut MotionStatistics, loaded: &Loaded, params: &MotionParams) {
    let mask = loaded.motion.u8s(MASK).unwrap_or_default();
    let visible = loaded.motion.u8s(VISIBLE).unwrap_or_default();
    let displacement = loaded
        .motion
        .f32s(crate::stages::motion::DISPLACEMENT)
        .unwrap_or_default();
    statistics.frames += loaded.episode.frames;
    statistics.cells += mask.len();
    statistics.cells_moving += mask.iter().filter(|&&m| m == 1).count();
    statistics.points += visible.len();
    for (i, &v) in visible.iter().enumerate() {
        if v == 1 {
            statistics.points_visible += 1;
            let (dx, dy) = (displacement[2 * i], displacement[2 * i + 1]);
            statistics.displacement_sum += f64::from((dx * dx + dy * dy).sqrt());
        }
    }
    if let (Some(truth), Some(camera)) = (
        &loaded.episode.true_motion,
        loaded.episode.camera(MAIN_CAMERA),
    ) {
        statistics.episodes_with_truth += 1;
        let cells = params.cells_side();
        let (h, w) = (camera.height, camera.width);
        for t in 0..loaded.episode.frames {
            let frame_truth = &truth[t * h * w..(t + 1) * h * w];
            let predicted = &mask[t * cells * cells..(t + 1) * cells * cells];
            for cy in 0..cells {
                for cx in 0..cells {
                    let (y0, y1) = (cy * h / cells, (cy + 1) * h / cells);
                    let (x0, x1) = (cx * w / cells, (cx + 1) * w / cells);
                    let total = (y1 - y0) * (x1 - x0);
                    let moving: usize = (y0..y1)
                        .map(|y| (x0..x1).filter(|&x| frame_truth[y * w + x] == 1).count())
                        .sum();
                    let truly = moving * 4 >= total && total > 0;
                    let said = predicted[cy * cells + cx] == 1;
                    statistics.true_intersection += usize::from(truly && said);
                    statistics.true_union += usize::from(truly || said);
                }
            }
        }
    }
}

fn write_thumbnail(out: &Path, loaded: &Loaded, params: &MotionParams) -> Result<String> {
    let camera = loaded
        .episode
        .camera(MAIN_CAMERA)
        .ok_or_else(|| PipelineError::Other("no main camera".into()))?;
    let t = loaded.episode.frames / 3;
    let cells = params.cells_side();
    let mask = loaded.motion.u8s(MASK).unwrap_or_default();
    let frame_mask = mask
        .get(t * cells * cells..(t + 1) * cells * cells)
        .unwrap_or_default();
    let png = card::thumbnail(
        camera.frame(t),
        camera.height,
        camera.width,
        frame_mask,
        cells,
    )?;
    let name = format!(
        "thumbnails/episode_{:06}_frame_{t:04}.png",
        loaded.episode.index
    );
    crate::atomic::write_atomic(&out.join(&name), &png)?;
    Ok(name)
}

/// Shards of an earlier run with another shard count are no longer part of the output.
fn remove_stale_shards(out: &Path, keep: &[ShardEntry]) -> Result<()> {
    let dir = out.join("shards");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(());
    };
    for entry in entries.flatten() {
        let name = format!("shards/{}", entry.file_name().to_string_lossy());
        if name.ends_with(".parquet") && !keep.iter().any(|e| e.file == name) {
            std::fs::remove_file(entry.path()).map_err(|e| PipelineError::io(entry.path(), e))?;
        }
    }
    Ok(())
}

/// One progress bar of a stage: episodes done out of the total, frames/s and ETA.
struct StageBar {
    bar: ProgressBar,
    frames: AtomicUsize,
    start: std::time::Instant,
}

impl StageBar {
    fn add(&self, frames: usize) {
        let total = self.frames.fetch_add(frames, Ordering::Relaxed) + frames;
        let seconds = self.start.elapsed().as_secs_f64().max(1e-3);
        self.bar
            .set_message(format!("{:.0} frames/s", total as f64 / seconds));
        self.bar.inc(1);
    }
}

/// One progress bar per stage, drawn on stderr when it is a terminal.
struct Progress {
    bars: indicatif::MultiProgress,
    ingest: StageBar,
    motion: StageBar,
    shards: ProgressBar,
}

impl Progress {
    fn new(enabled: bool, assignment: &[Vec<(u32, usize, EpisodeRef)>], shards: usize) -> Progress {
        let bars = if enabled {
            indicatif::MultiProgress::new()
        } else {
            indicatif::MultiProgress::with_draw_target(indicatif::ProgressDrawTarget::hidden())
        };
        let episodes: usize = assignment.iter().map(Vec::len).sum();
        let bar = |name: &str, unit: &str, length: usize| {
            let bar = bars.add(ProgressBar::new(length as u64));
            let template =
                format!("{{prefix:>7}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}} eta {{eta}}");
            if let Ok(style) = ProgressStyle::with_template(&template) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar.set_prefix(name.to_string());
            bar
        };
        let stage = |name: &str| StageBar {
            bar: bar(name, "episodes", episodes),
            frames: AtomicUsize::new(0),
            start: std::time::Instant::now(),
        };
        Progress {
            ingest: stage("ingest"),
            motion: stage("motion"),
            shards: bar("shards", "shards", shards),
            bars,
        }
    }

    fn abandon(&self) {
        let _ = self.bars.clear();
    }

    fn finish(&self) {
        let _ = self.bars.clear();
    }
}
