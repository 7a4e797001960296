//! Command-line interface of `prep`.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use deltavla_core::ShardManifest;
use deltavla_kernels::{DeviceOptions, DeviceSelector, GpuDevice};

use crate::run::{EngineChoice, ModelBackend, OnError};
use crate::stages::motion::{MotionEnd, TrackerChoice};
use crate::stages::semantics::Precision;

#[derive(Debug, Parser)]
#[command(
    name = "prep",
    version,
    about = "Turn robot demonstration datasets into pseudo-labelled Parquet shards on the GPU",
    long_about = "Turn robot demonstration datasets into pseudo-labelled Parquet shards on the GPU.\n\n\
                  `prep run --dataset libero` runs the staged job (ingest → GPU preprocessing → motion masks → \
                  depth → semantics → Parquet shards + data card). Without --source it runs on a small embedded \
                  synthetic sample, so it works on a fresh machine."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Say more (-v: debug notes, -vv: everything).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// Say only warnings and errors, and draw no progress bars.
    #[arg(short, long, global = true)]
    pub quiet: bool,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the preprocessing job: ingest, GPU preprocessing, labels, Parquet shards and a data card.
    /// With --plan: compute a sealed plan's shards (--worker i/N: one slice; else all, then merge).
    Run(Box<RunArgs>),
    /// Scan the sources once and seal the work into OUT/plan.json (the same options as `prep run`):
    /// every episode with its content hash, the stages with their weights, shards balanced by frames.
    Plan(Box<RunArgs>),
    /// Which shards of a plan are done, which workers are running (or stale), what is missing; the
    /// exit status is 0 only when every shard is done.
    Status {
        /// The plan (OUT/plan.json, or its object-store URL, e.g. s3://bucket/prefix/plan.json).
        #[arg(long)]
        plan: PathBuf,
        /// A worker whose heartbeat is older than this many seconds is reported stale.
        #[arg(long, default_value_t = 900)]
        stale_after: u64,
    },
    /// Check every shard's completion record and bytes, then write shards.json and the data card.
    Merge {
        /// The plan (OUT/plan.json, or its object-store URL, e.g. s3://bucket/prefix/plan.json).
        #[arg(long)]
        plan: PathBuf,
    },
    /// List the GPU adapters wgpu can see and say which one `--device` would pick.
    Devices(DeviceArgs),
    /// Re-hash an output directory's shards against its shard manifest and report mismatches.
    Verify {
        /// Output directory of `prep run` (holds shards.json), or its object-store prefix.
        dir: PathBuf,
    },
    /// Print the shard schema, label provenance and a summary of an output directory.
    Inspect {
        /// Output directory of `prep run`.
        dir: PathBuf,
    },
    /// Run one label model on one image, to look at what a checkpoint produces.
    Infer {
        #[command(subcommand)]
        model: InferModel,
    },
}

#[derive(Debug, Subcommand)]
pub enum InferModel {
    /// CoTracker3: tracks a grid of points from the first frame through a clip and draws them over it.
    Track {
        /// A weights directory with CoTracker3 (scaled_offline.pth, baseline_offline.pth, or cotracker3.json).
        #[arg(long)]
        weights: PathBuf,
        /// The clip's frames, in order (PNG, same size; at least two).
        #[arg(long, num_args = 2..)]
        frames: Vec<PathBuf>,
        /// Spacing of the query grid on the first frame (pixels).
        #[arg(long, default_value_t = 16)]
        grid_step: usize,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// Depth-Anything V2: writes the relative inverse depth as a colour-mapped PNG (near = bright).
    Depth {
        /// A checkpoint (depth_anything_v2_vits/vitb/vitl .pth or .safetensors) or a weights directory.
        #[arg(long)]
        weights: PathBuf,
        /// Input image (PNG).
        #[arg(long)]
        image: PathBuf,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
}

/// A camera the motion stage can track.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MotionCamera {
    /// The main camera (LIBERO's agent view).
    Main,
    /// The wrist camera (LIBERO's eye-in-hand view).
    Wrist,
}

/// `--dataset`: a name for the card — lower-case letters, digits, `_` and `-`.
fn dataset_name(value: &str) -> Result<String, String> {
    let ok = !value.is_empty()
        && value
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-');
    if ok {
        Ok(value.to_string())
    } else {
        Err(format!(
            "'{value}' is not a dataset name: use lower-case letters, digits, '_' and '-' (e.g. libero, libero_spatial, my_robot)"
        ))
    }
}

/// `--format`'s values: auto and every name in the source registry.
fn format_names() -> clap::builder::PossibleValuesParser {
    let names = std::iter::once("auto").chain(crate::sources::FORMATS.iter().map(|f| f.name));
    clap::builder::PossibleValuesParser::new(names)
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The dataset's name, recorded in the data card (e.g. libero, libero_spatial, my_robot). How the
    /// source is read is `--format`'s business.
    #[arg(long, value_parser = dataset_name, required_unless_present = "plan")]
    pub dataset: Option<String>,
    /// A sealed plan (OUT/plan.json from `prep plan`): its options, episodes and shards are used, and the
    /// output goes to the plan's directory. Only --worker, --workers, --jobs and --device may be given.
    #[arg(long, conflicts_with_all = ["dataset", "source", "format", "roles", "instruction", "fps",
        "rotate_180", "weights", "out", "engine", "model_backend", "on_error", "episodes_per_shard",
        "tracker", "motion_resolution", "motion_grid_step", "motion_gap", "motion_threshold",
        "motion_end", "motion_cameras", "motion_pool", "semantics_pool", "semantics_precision",
        "semantics_batch", "depth_batch"])]
    pub plan: Option<PathBuf>,
    /// With --plan: compute slice i of N (shards s with s mod N = i). Without it the slice comes from
    /// SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT or JOB_COMPLETION_INDEX (with --workers); with none
    /// of them, every shard is computed and merged.
    #[arg(long, requires = "plan", value_parser = crate::cluster::WorkerSlot::parse)]
    pub worker: Option<crate::cluster::WorkerSlot>,
    /// With --plan: the number of workers, when the index comes from JOB_COMPLETION_INDEX.
    #[arg(long, requires = "plan")]
    pub workers: Option<usize>,
    /// Dataset directory, or an object-store prefix (s3://, gs://, az://: mirrored to a local staging
    /// directory first); without it the embedded synthetic sample is used.
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// The source's format: auto (recognised from the path), lerobot (v2.x / v3.x, images or MP4 video),
    /// libero-hdf5, mcap (ROS 2 / Foxglove recordings) or rlds (TFRecord files, one episode per record).
    #[arg(long, default_value = "auto", value_parser = format_names())]
    pub format: String,
    /// Which stream plays a role, overriding the format's default (repeatable): ROLE=NAME with ROLE one of
    /// main_camera, wrist_camera, state, action, instruction, episode_marker (MCAP). Vectors may join
    /// streams with '+', e.g. state=ee_states+gripper_states.
    #[arg(long = "role", value_name = "ROLE=NAME", value_parser = crate::sources::roles::parse_choice)]
    pub roles: Vec<(crate::sources::Role, String)>,
    /// Every episode's language instruction (instead of reading one from the source).
    #[arg(long)]
    pub instruction: Option<String>,
    /// The frame rate: for sources that record none (RLDS, 20 by default) or are sampled at one (MCAP).
    #[arg(long)]
    pub fps: Option<f32>,
    /// The cameras were mounted upside-down: turn every frame 180° on ingest.
    #[arg(long)]
    pub rotate_180: bool,
    /// Directory holding label-model weights under their official file names.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output directory for shards and the data card, or an object-store prefix (s3://bucket/prefix,
    /// gs://, az://; computed in $DELTAVLA_STAGING, then uploaded).
    #[arg(long, default_value = "out/libero")]
    pub out: PathBuf,
    /// Threads: episodes processed in parallel, and the CPU backend's threads inside them (default: every
    /// core). Output bytes do not depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Where the kernels run.
    #[arg(long, value_enum, default_value_t = EngineChoice::Wgpu)]
    pub engine: EngineChoice,
    /// Where the label models run: Burn's wgpu backend on the engine's adapter, or Burn's CPU backend
    /// (auto: wgpu on a real GPU, the CPU backend otherwise).
    #[arg(long, value_enum, default_value_t = ModelBackend::Auto)]
    pub model_backend: ModelBackend,
    /// What to do with an episode whose data is bad.
    #[arg(long, value_enum, default_value_t = OnError::Fail)]
    pub on_error: OnError,
    /// Target number of episodes per Parquet shard.
    #[arg(long, default_value_t = 20)]
    pub episodes_per_shard: usize,
    /// Motion: the point tracker.
    #[arg(long, value_enum, default_value_t = TrackerChoice::Auto)]
    pub tracker: TrackerChoice,
    /// Motion: side of the square tracking resolution (pixels).
    #[arg(long, default_value_t = 224)]
    pub motion_resolution: usize,
    /// Motion: spacing of the query-point grid (pixels of the tracking resolution).
    #[arg(long, default_value_t = 8)]
    pub motion_grid_step: usize,
    /// Motion: frames between t and the frame it is tracked to.
    #[arg(long, default_value_t = 3)]
    pub motion_gap: usize,
    /// Motion: τ, the displacement (pixels of the tracking resolution) above which a cell moves.
    #[arg(long, default_value_t = 1.0)]
    pub motion_threshold: f32,
    /// Motion: the last `gap` frames of an episode: clamp the target to the last frame, or leave them
    /// untracked (zero, as DreamVLA pads them).
    #[arg(long, value_enum, default_value_t = MotionEnd::Clamp)]
    pub motion_end: MotionEnd,
    /// Motion: the cameras tracked (`main`, or `main,wrist` for the wrist camera's columns too).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "main")]
    pub motion_cameras: Vec<MotionCamera>,
    /// Motion: grid points pooled per mask cell side.
    #[arg(long, default_value_t = 2)]
    pub motion_pool: usize,
    /// Semantics: average-pooling factor on the SAM embedding grid (64 → 16 with 4).
    #[arg(long, default_value_t = 4)]
    pub semantics_pool: usize,
    /// Semantics: storage precision of the pooled features.
    #[arg(long, value_enum, default_value_t = Precision::F16)]
    pub semantics_precision: Precision,
    /// Semantics: frames per forward pass of the SAM encoder.
    #[arg(long, default_value_t = crate::stages::semantics::DEFAULT_SEMANTICS_BATCH)]
    pub semantics_batch: usize,
    /// Depth: frames per forward pass of Depth-Anything V2.
    #[arg(long, default_value_t = crate::stages::depth::DEFAULT_DEPTH_BATCH)]
    pub depth_batch: usize,
    #[command(flatten)]
    pub device: DeviceArgs,
}

#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// GPU adapter: auto (best), cpu (software, e.g. llvmpipe), gpu, #N (the N-th adapter `prep devices` lists), or part of its name.
    /// Defaults to $DELTAVLA_DEVICE, else auto.
    #[arg(long)]
    pub device: Option<String>,
}

impl DeviceArgs {
    pub fn options(&self) -> anyhow::Result<DeviceOptions> {
        Ok(DeviceOptions {
            selector: DeviceSelector::from_flag_or_env(self.device.as_deref())?,
            backends: None,
        })
    }
}

pub fn main_with(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Devices(args) => devices(&args),
        Command::Run(args) => match &args.plan {
            Some(plan) => run_planned(&args, plan, !cli.quiet),
            None => run(&args, !cli.quiet),
        },
        Command::Plan(args) => plan(&args, !cli.quiet),
        Command::Status { plan, stale_after } => status(&plan, stale_after),
        Command::Merge { plan } => merge(&plan),
        Command::Verify { dir } => verify(&dir),
        Command::Inspect { dir } => crate::inspect::inspect(&dir),
        Command::Infer {
            model:
                InferModel::Track {
                    weights,
                    frames,
                    grid_step,
                    out,
                },
        } => {
            let result = crate::infer_track::infer_track(&weights, &frames, grid_step, &out)?;
            deltavla_core::outln!(
                "prep infer track: {} points over {} frames of {}×{} with {}; {} visible at the end, mean displacement {:.2} px → {}",
                result.points,
                frames.len(),
                result.width,
                result.height,
                result.weights,
                result.visible_at_end,
                result.mean_displacement,
                out.display()
            )?;
            Ok(())
        }
        Command::Infer {
            model:
                InferModel::Depth {
                    weights,
                    image,
                    out,
                },
        } => {
            let result = crate::infer::infer_depth(&weights, &image, &out)?;
            let (lo, hi) = result
                .depth
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                });
            deltavla_core::outln!(
                "prep infer depth: {}×{} from {}; relative inverse depth {lo:.4} … {hi:.4} → {}",
                result.width,
                result.height,
                result.producer,
                out.display()
            )?;
            Ok(())
        }
    }
}

/// The options `args` ask for.
fn run_options(args: &RunArgs, progress: bool) -> anyhow::Result<crate::run::RunOptions> {
    if !args.motion_cameras.contains(&MotionCamera::Main) {
        anyhow::bail!("--motion-cameras must include main (the labels the trainer reads are the main camera's)");
    }
    Ok(crate::run::RunOptions {
        source: args.source.clone(),
        source_url: None,
        format: Some(args.format.clone()),
        roles: crate::sources::RoleChoices {
            names: args.roles.clone(),
            instruction: args.instruction.clone(),
            fps: args.fps,
            rotate_180: args.rotate_180,
        },
        dataset: args.dataset.clone().unwrap_or_default(),
        weights: args.weights.clone(),
        out: args.out.clone(),
        jobs: args.jobs.unwrap_or_else(|| {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        }),
        engine: args.engine,
        model_backend: args.model_backend,
        device: args.device.options()?,
        on_error: args.on_error,
        episodes_per_shard: args.episodes_per_shard,
        motion: crate::stages::motion::MotionParams {
            resolution: args.motion_resolution,
            grid_step: args.motion_grid_step,
            gap: args.motion_gap,
            threshold_px: args.motion_threshold,
            pool: args.motion_pool,
            end: args.motion_end,
            wrist: args.motion_cameras.contains(&MotionCamera::Wrist),
        },
        tracker: args.tracker,
        semantics: crate::stages::semantics::SemanticsParams {
            pool: args.semantics_pool,
            precision: args.semantics_precision,
            batch: args.semantics_batch,
        },
        depth_batch: args.depth_batch,
        progress,
    })
}

/// The arguments of `args` that fix the output, every one spelled out and paths absolute: what a plan
/// seals, and what its workers parse back (no --out, --jobs or --device, which are the worker's own).
fn canonical_args(args: &RunArgs) -> anyhow::Result<Vec<String>> {
    fn name<T: ValueEnum>(value: &T) -> String {
        value
            .to_possible_value()
            .map(|v| v.get_name().to_string())
            .unwrap_or_default()
    }
    let absolute = |p: &std::path::Path| -> anyhow::Result<String> {
        Ok(std::path::absolute(p)?.display().to_string())
    };
    let mut out: Vec<String> = Vec::new();
    let mut flag = |f: &str, v: String| {
        out.push(format!("--{f}"));
        out.push(v);
    };
    flag("dataset", args.dataset.clone().unwrap_or_default());
    if let Some(source) = &args.source {
        let text = source.display().to_string();
        if crate::storage::is_remote(&text) {
            flag("source", text);
        } else {
            flag("source", absolute(source)?);
        }
    }
    flag("format", args.format.clone());
    for (role, stream) in &args.roles {
        flag("role", format!("{}={stream}", role.name()));
    }
    if let Some(text) = &args.instruction {
        flag("instruction", text.clone());
    }
    if let Some(fps) = args.fps {
        flag("fps", fps.to_string());
    }
    if let Some(weights) = &args.weights {
        flag("weights", absolute(weights)?);
    }
    flag("engine", name(&args.engine));
    flag("model-backend", name(&args.model_backend));
    flag("on-error", name(&args.on_error));
    flag("episodes-per-shard", args.episodes_per_shard.to_string());
    flag("tracker", name(&args.tracker));
    flag("motion-resolution", args.motion_resolution.to_string());
    flag("motion-grid-step", args.motion_grid_step.to_string());
    flag("motion-gap", args.motion_gap.to_string());
    flag("motion-threshold", args.motion_threshold.to_string());
    flag("motion-end", name(&args.motion_end));
    let cameras: Vec<String> = args.motion_cameras.iter().map(name).collect();
    flag("motion-cameras", cameras.join(","));
    flag("motion-pool", args.motion_pool.to_string());
    flag("semantics-pool", args.semantics_pool.to_string());
    flag("semantics-precision", name(&args.semantics_precision));
    flag("semantics-batch", args.semantics_batch.to_string());
    flag("depth-batch", args.depth_batch.to_string());
    if args.rotate_180 {
        out.push("--rotate-180".into());
    }
    Ok(out)
}

/// Builds rayon's global pool with `jobs` threads (once per process, before any parallel work).
fn thread_pool(jobs: usize) {
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs.max(1))
        .build_global()
    {
        tracing::debug!("rayon's global pool was already built: {e}");
    }
}

fn plan(args: &RunArgs, progress: bool) -> anyhow::Result<()> {
    if args.plan.is_some() || args.worker.is_some() || args.workers.is_some() {
        anyhow::bail!(
            "`prep plan` makes a plan: --plan, --worker and --workers belong to `prep run`"
        );
    }
    let mut options = run_options(args, progress)?;
    let resolved = crate::storage::resolve::resolve(&mut options)?;
    thread_pool(options.jobs);
    let start = std::time::Instant::now();
    let sealed = crate::cluster::seal(
        &options,
        canonical_args(args)?,
        resolved.out,
        resolved.source.as_deref(),
    )?;
    let frames: usize = sealed.body.episodes.iter().map(|e| e.frames).sum();
    deltavla_core::outln!(
        "prep plan: {} episodes, {frames} frames in {} shards → {} (sha256 {}) in {:.1} s",
        sealed.body.episodes.len(),
        sealed.body.shards.len(),
        crate::cluster::record::location(&sealed, crate::cluster::PLAN_FILE).display(),
        &sealed.sha256[..16],
        start.elapsed().as_secs_f64()
    )?;
    Ok(())
}

/// `prep run --plan`: this worker's slice, or every shard and the merge.
fn run_planned(args: &RunArgs, plan_path: &std::path::Path, progress: bool) -> anyhow::Result<()> {
    let sealed = crate::cluster::SealedPlan::open(&plan_path.display().to_string())?;
    let mut argv: Vec<String> = vec!["prep".into(), "run".into()];
    argv.extend(sealed.body.args.iter().cloned());
    argv.extend(["--out".into(), sealed.out.display().to_string()]);
    let Command::Run(planned) = Cli::try_parse_from(&argv)
        .map_err(|e| {
            anyhow::anyhow!(
                "{}: the plan's arguments do not parse: {e}",
                plan_path.display()
            )
        })?
        .command
    else {
        anyhow::bail!(
            "{}: the plan's arguments are not a `prep run`",
            plan_path.display()
        );
    };
    let mut options = run_options(&planned, progress)?;
    // A source in object storage is mirrored here too; the output is the plan's (staged when remote).
    crate::storage::resolve::resolve(&mut options)?;
    if let Some(jobs) = args.jobs {
        options.jobs = jobs;
    }
    options.device = args.device.options()?;
    if args.device.device.is_none()
        && std::env::var("DELTAVLA_DEVICE").map_or(true, |v| v.trim().is_empty())
        && options.engine == crate::run::EngineChoice::Wgpu
    {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.trim().is_empty());
        if let Some((slot, from)) = crate::cluster::local_gpu::slot_from(var) {
            let adapters = deltavla_kernels::list_adapters(&options.device);
            if let Some(index) = crate::cluster::local_gpu::adapter_for(&adapters, slot) {
                tracing::info!("GPU slot {slot} (from {from}): adapter #{index}");
                options.device.selector = deltavla_kernels::DeviceSelector::Index(index);
            }
        }
    }
    thread_pool(options.jobs);
    let slot = match args.worker {
        Some(slot) => Some(slot),
        None => crate::cluster::WorkerSlot::from_environment(args.workers)
            .map_err(anyhow::Error::msg)?,
    };
    let start = std::time::Instant::now();
    let slot_or_all = slot.unwrap_or(crate::cluster::WorkerSlot { index: 0, count: 1 });
    let report = crate::cluster::run_slice(&sealed, &options, slot_or_all)?;
    deltavla_core::outln!(
        "prep run: worker {} of plan {}: {} shards ({} computed, {} already done, {} committed first by another worker) in {:.1} s",
        slot_or_all.name(),
        &sealed.sha256[..16],
        report.shards,
        report.computed,
        report.skipped,
        report.raced,
        start.elapsed().as_secs_f64()
    )?;
    if slot.is_none() {
        merge(plan_path)?;
    }
    Ok(())
}

fn status(plan_path: &std::path::Path, stale_after: u64) -> anyhow::Result<()> {
    use crate::cluster::ShardState;
    let sealed = crate::cluster::SealedPlan::open(&plan_path.display().to_string())?;
    let status = crate::cluster::status(&sealed, stale_after)?;
    let done = status
        .shards
        .iter()
        .filter(|(_, s)| matches!(s, ShardState::Done { .. }))
        .count();
    for (file, state) in &status.shards {
        let said = match state {
            ShardState::Done { worker, host } => format!("done (worker {worker} on {host})"),
            ShardState::Damaged => "DAMAGED (a record, but the file is missing or changed)".into(),
            ShardState::Missing => "missing".into(),
        };
        deltavla_core::outln!("{file}: {said}")?;
    }
    for worker in &status.workers {
        let beat = &worker.heartbeat;
        deltavla_core::outln!(
            "worker {} on {} (pid {}): {}/{} shards, last heartbeat {} s ago{}",
            beat.worker,
            beat.host,
            beat.pid,
            beat.shards_done,
            beat.shards_total,
            crate::cluster::record::now_unix().saturating_sub(beat.updated_unix),
            if worker.stale { " — STALE" } else { "" }
        )?;
    }
    deltavla_core::outln!(
        "prep status: {done} of {} shards done{}",
        status.shards.len(),
        if status.all_done() {
            "; run `prep merge`"
        } else {
            ""
        }
    )?;
    if status.all_done() {
        Ok(())
    } else {
        anyhow::bail!("{} shards are not done", status.shards.len() - done)
    }
}

fn merge(plan_path: &std::path::Path) -> anyhow::Result<()> {
    let sealed = crate::cluster::SealedPlan::open(&plan_path.display().to_string())?;
    let report = crate::cluster::merge(&sealed)?;
    let location = |name: &str| crate::cluster::record::location(&sealed, name);
    deltavla_core::outln!(
        "prep merge: {} shards, {} episodes, {} frames from {} worker(s) → {}",
        report.shards,
        report.episodes,
        report.frames,
        report.workers.len(),
        location(deltavla_core::schema::MANIFEST_FILE).display()
    )?;
    deltavla_core::outln!(
        "prep merge: data card: {}",
        location(crate::card::CARD_MARKDOWN).display()
    )?;
    Ok(())
}

fn run(args: &RunArgs, progress: bool) -> anyhow::Result<()> {
    if args.worker.is_some() || args.workers.is_some() {
        anyhow::bail!("--worker and --workers compute a slice of a sealed plan: add --plan OUT/plan.json (made by `prep plan`)");
    }
    let mut options = run_options(args, progress)?;
    let resolved = crate::storage::resolve::resolve(&mut options)?;
    // Everything inside an episode (the CPU backend, the CPU references) runs on rayon's global pool:
    // --jobs threads, like the episodes themselves.
    thread_pool(options.jobs);
    let start = std::time::Instant::now();
    let report = crate::run::run(&options)?;
    let seconds = start.elapsed().as_secs_f64();
    deltavla_core::outln!(
        "prep: {} episodes, {} frames → {} ({} shards written, {} unchanged; {} stage runs computed, {} cached; {} quarantined) in {seconds:.1} s",
        report.episodes,
        report.frames,
        args.out.display(),
        report.shards_written,
        report.shards_unchanged,
        report.stage_runs_computed,
        report.stage_runs_cached,
        report.quarantined
    )?;
    let card = match &resolved.out {
        Some(remote) => {
            let published = crate::storage::resolve::publish_run(remote, &options.out)?;
            deltavla_core::outln!(
                "prep: published to {} ({} files uploaded, {} unchanged; staged in {})",
                remote.url(),
                published.uploaded,
                published.unchanged,
                options.out.display()
            )?;
            if report.shards_written == 0
                && report.stage_runs_computed == 0
                && published.uploaded == 0
            {
                deltavla_core::outln!("prep: up to date: nothing was recomputed or rewritten")?;
            }
            remote.url_of(crate::card::CARD_MARKDOWN)
        }
        None => {
            if report.shards_written == 0 && report.stage_runs_computed == 0 {
                deltavla_core::outln!("prep: up to date: nothing was recomputed or rewritten")?;
            }
            args.out
                .join(crate::card::CARD_MARKDOWN)
                .display()
                .to_string()
        }
    };
    deltavla_core::outln!("prep: data card: {card}")?;
    Ok(())
}

fn verify(dir: &std::path::Path) -> anyhow::Result<()> {
    let url = dir.display().to_string();
    if crate::storage::is_remote(&url) {
        let (shards, problems) = crate::storage::resolve::verify_remote(&url)?;
        for problem in &problems {
            deltavla_core::outln!("MISMATCH {problem}")?;
        }
        if !problems.is_empty() {
            anyhow::bail!(
                "{} of {shards} shards do not match the manifest",
                problems.len()
            );
        }
        deltavla_core::outln!("prep verify: {shards} shards match {url}/shards.json")?;
        return Ok(());
    }
    let manifest = ShardManifest::load(dir)?;
    let problems = manifest.verify(dir);
    if problems.is_empty() {
        deltavla_core::outln!(
            "prep verify: {} shards match {}",
            manifest.shards.len(),
            ShardManifest::path(dir).display()
        )?;
        Ok(())
    } else {
        for problem in &problems {
            deltavla_core::outln!("MISMATCH {problem}")?;
        }
        anyhow::bail!(
            "{} of {} shards do not match the manifest",
            problems.len(),
            manifest.shards.len()
        )
    }
}

fn devices(args: &DeviceArgs) -> anyhow::Result<()> {
    let options = args.options()?;
    let adapters = deltavla_kernels::list_adapters(&options);
    for adapter in &adapters {
        deltavla_core::outln!("{adapter}")?;
        deltavla_core::outln!("    {}", adapter.capabilities)?;
    }
    let chosen = GpuDevice::open(&options)?;
    deltavla_core::outln!("selected: {}", chosen.describe())?;
    Ok(())
}
