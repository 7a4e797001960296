//! Command-line interface of `prep`.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use deltavla_kernels::{DeviceOptions, DeviceSelector, GpuDevice};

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
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the preprocessing job: ingest, GPU preprocessing, labels, Parquet shards and a data card.
    Run(RunArgs),
    /// List the GPU adapters wgpu can see and say which one `--device` would pick.
    Devices(DeviceArgs),
    /// Re-hash an output directory's shards against its shard manifest and report mismatches.
    Verify {
        /// Output directory of `prep run` (holds shards.json).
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

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EngineArg {
    /// WGSL kernels on the wgpu device chosen by --device.
    Wgpu,
    /// Plain-Rust CPU references: slow, but bit-identical on every machine.
    Cpu,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PrecisionArg {
    F16,
    F32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnErrorArg {
    /// Stop at the first bad episode, naming its file and episode.
    Fail,
    /// Quarantine bad episodes (listed in the data card) and go on.
    Skip,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Dataset {
    /// LIBERO (LeRobot-format or the original HDF5 files; the embedded sample without --source).
    Libero,
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Which dataset family the source is.
    #[arg(long, value_enum)]
    pub dataset: Dataset,
    /// Dataset directory; without it the embedded synthetic sample is used.
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Directory holding label-model weights under their official file names.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output directory for shards and the data card.
    #[arg(long, default_value = "out/libero")]
    pub out: PathBuf,
    /// Episodes processed in parallel (output bytes do not depend on it).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Where the kernels run.
    #[arg(long, value_enum, default_value_t = EngineArg::Wgpu)]
    pub engine: EngineArg,
    /// What to do with an episode whose data is bad.
    #[arg(long, value_enum, default_value_t = OnErrorArg::Fail)]
    pub on_error: OnErrorArg,
    /// Target number of episodes per Parquet shard.
    #[arg(long, default_value_t = 20)]
    pub episodes_per_shard: usize,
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
    /// Motion: grid points pooled per mask cell side.
    #[arg(long, default_value_t = 2)]
    pub motion_pool: usize,
    /// Semantics: average-pooling factor on the SAM embedding grid (64 → 16 with 4).
    #[arg(long, default_value_t = 4)]
    pub semantics_pool: usize,
    /// Semantics: storage precision of the pooled features.
    #[arg(long, value_enum, default_value_t = PrecisionArg::F16)]
    pub semantics_precision: PrecisionArg,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub device: DeviceArgs,
}

#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// GPU adapter: auto (best), cpu (software, e.g. llvmpipe), gpu, #<index>, or part of its name.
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
        Command::Run(args) => run(&args),
        Command::Verify { dir } => verify(&dir),
        Command::Inspect { dir } => crate::inspect::inspect(&dir),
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
            println!(
                "prep infer depth: {}×{} from {}; relative inverse depth {lo:.4} … {hi:.4} → {}",
                result.width,
                result.height,
                result.producer,
                out.display()
            );
            Ok(())
        }
    }
}

fn run(args: &RunArgs) -> anyhow::Result<()> {
    let options = crate::run::RunOptions {
        source: args.source.clone(),
        weights: args.weights.clone(),
        out: args.out.clone(),
        jobs: args.jobs,
        engine: match args.engine {
            EngineArg::Wgpu => crate::run::EngineChoice::Wgpu,
            EngineArg::Cpu => crate::run::EngineChoice::Cpu,
        },
        device: args.device.options()?,
        on_error: match args.on_error {
            OnErrorArg::Fail => crate::run::OnError::Fail,
            OnErrorArg::Skip => crate::run::OnError::Skip,
        },
        episodes_per_shard: args.episodes_per_shard,
        motion: crate::stages::motion::MotionParams {
            resolution: args.motion_resolution,
            grid_step: args.motion_grid_step,
            gap: args.motion_gap,
            threshold_px: args.motion_threshold,
            pool: args.motion_pool,
        },
        semantics: crate::stages::semantics::SemanticsParams {
            pool: args.semantics_pool,
            half_precision: args.semantics_precision == PrecisionArg::F16,
        },
        progress: !args.quiet,
    };
    let start = std::time::Instant::now();
    let report = crate::run::run(&options)?;
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "prep: {} episodes, {} frames → {} ({} shards written, {} unchanged; {} stage runs computed, {} cached; {} quarantined) in {seconds:.1} s",
        report.episodes,
        report.frames,
        args.out.display(),
        report.shards_written,
        report.shards_unchanged,
        report.stage_runs_computed,
        report.stage_runs_cached,
        report.quarantined
    );
    if report.shards_written == 0 && report.stage_runs_computed == 0 {
        println!("prep: up to date: nothing was recomputed or rewritten");
    }
    println!(
        "prep: data card: {}",
        args.out.join(crate::card::CARD_MARKDOWN).display()
    );
    Ok(())
}

fn verify(dir: &std::path::Path) -> anyhow::Result<()> {
    let manifest = crate::shards::manifest::ShardManifest::load(dir)?;
    let problems = manifest.verify(dir);
    if problems.is_empty() {
        println!(
            "prep verify: {} shards match {}",
            manifest.shards.len(),
            dir.join(crate::shards::manifest::MANIFEST_FILE).display()
        );
        Ok(())
    } else {
        for problem in &problems {
            println!("MISMATCH {problem}");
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
    let adapters = deltavla_kernels::device::list_adapters(&options);
    for adapter in &adapters {
        println!("{adapter}");
    }
    let chosen = GpuDevice::open(&options)?;
    println!("selected: {}", chosen.describe());
    Ok(())
}
