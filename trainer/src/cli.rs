//! Command-line interface of `train`.

use std::path::PathBuf;

use std::sync::{Arc, Mutex};

use clap::{Parser, Subcommand};

use crate::data::DatasetIndex;
use crate::manifest::{Backend, Manifest};
use crate::serve::{server, CheckpointChoice, FrameOrientation, Policy};

#[derive(Debug, Parser)]
#[command(
    name = "train",
    version,
    about = "Train the ΔVLA policy (PWKE → LWVQ → policy with CV-Atten) on shards written by `prep`",
    long_about = "Train the ΔVLA policy on shards written by `prep`.\n\n\
                  One TOML manifest per experiment names the shard directories, model sizes, the stage to run \
                  (pwke, lwvq, policy, or all three in order), optimiser, steps, seed, backend (cpu or wgpu), \
                  and checkpoint/log directories. See manifests/ for examples.\n\n\
                  `train serve --run DIR` serves a trained run to simulator clients (openpi's websocket \
                  policy protocol); eval/libero_eval.py drives the LIBERO simulator against it.",
    subcommand_negates_reqs = true,
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Experiment manifest (TOML), e.g. manifests/tiny.toml.
    #[arg(long, required = true)]
    pub manifest: Option<PathBuf>,
    /// Continue from the latest checkpoint in the manifest's checkpoint directory (an error when there
    /// is none: a typo in the directory must not silently start over).
    #[arg(long, conflicts_with = "resume_or_start")]
    pub resume: bool,
    /// Continue from the latest checkpoint when there is one, else start from the beginning.
    #[arg(long)]
    pub resume_or_start: bool,
    /// Say more (-v: debug notes, -vv: everything).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Say only warnings and errors.
    #[arg(short, long, global = true)]
    pub quiet: bool,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve a trained run's policy over openpi's websocket protocol (msgpack observations
    /// `observation/image`, `observation/wrist_image`, `observation/state`, `prompt`; replies `actions`).
    Serve(ServeArgs),
    /// Fold LoRA adapters (a PEFT-layout directory: adapter_model.safetensors + adapter_config.json) into
    /// a Hugging Face checkpoint directory (e.g. openvla/openvla-7b), writing a new directory with the
    /// same shards, index and dtypes in which only the adapted weights changed.
    LoraMerge(LoraMergeArgs),
}

#[derive(Debug, clap::Args)]
pub struct LoraMergeArgs {
    /// The base checkpoint directory (model.safetensors.index.json + shards, or model.safetensors).
    #[arg(long)]
    pub base: PathBuf,
    /// The adapter directory.
    #[arg(long)]
    pub adapters: PathBuf,
    /// Where the merged directory is written (created; its shards are replaced atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Where the merged weights are computed.
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: Backend,
}

/// `train lora-merge`.
fn lora_merge(args: LoraMergeArgs) -> anyhow::Result<()> {
    if args.out == args.base {
        anyhow::bail!(
            "--out must not be the base directory {}",
            args.base.display()
        );
    }
    let base = deltavla_models::HfCheckpoint::open(&args.base)?;
    let device = crate::context::device_for(args.backend);
    let report = deltavla_models::write_merged(&base, &args.adapters, &args.out, &device)?;
    deltavla_core::outln!(
        "train lora-merge: {} adapted weights merged, {} files written to {}",
        report.merged_tensors,
        report.copied_files,
        args.out.display()
    )?;
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// The run: its log directory (holding run.json), or a directory with exactly one such child.
    #[arg(long)]
    pub run: PathBuf,
    /// Which policy checkpoint: a step number, `latest`, or `best` (closed-loop evaluation's pick).
    #[arg(long, default_value = "latest")]
    pub checkpoint: CheckpointChoice,
    /// Port to listen on (0: any free port; the chosen one is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Address to listen on. Loopback by default: the protocol has no authentication.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Orientation of incoming frames: `libero-sim` (as the simulator renders them, upside down; turned
    /// like raw LIBERO HDF5 frames) or `upright` (already turned, as openpi's LIBERO example sends them).
    #[arg(long, value_enum, default_value = "libero-sim")]
    pub frames: FrameOrientation,
    /// Model backend (default: the manifest's train.backend).
    #[arg(long, value_enum)]
    pub backend: Option<Backend>,
}

/// `train serve`: load the run, print where it listens, serve until killed.
fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let policy = Policy::load(&args.run, args.checkpoint, args.frames, args.backend)?;
    let (dir, step) = policy.checkpoint();
    tracing::info!("serving {} (policy step {step})", dir.display());
    tracing::info!("preprocessing: {}", server::preprocessing(&policy));
    let handle = server::start(
        Arc::new(Mutex::new(policy)),
        &format!("{}:{}", args.host, args.port),
    )?;
    deltavla_core::outln!("train serve: listening on ws://{}", handle.address())?;
    handle.wait();
    Ok(())
}

/// Runs `train`. Its stdout lines are notes about a job whose product is files: a closed stdout does not
/// stop the training (unlike `prep inspect`, whose product is its output).
pub fn main_with(cli: Cli) -> anyhow::Result<()> {
    let path = match cli.command {
        Some(Command::Serve(args)) => return serve(args),
        Some(Command::LoraMerge(args)) => return lora_merge(args),
        None => cli
            .manifest
            .ok_or_else(|| anyhow::anyhow!("--manifest is required"))?,
    };
    let manifest = Manifest::load(&path)?;
    let index = DatasetIndex::open(&manifest.data.shards)?;
    let chunk = manifest.data.chunk;
    let gap = manifest.data.gap.unwrap_or(chunk);
    if gap != chunk {
        tracing::warn!(
            "data.gap (LWVQ's window n) is {gap} but data.chunk (K) is {chunk}; the paper's n is the action-chunk length"
        );
    }
    let frames: usize = index.episodes.iter().map(|e| e.frames).sum();
    let _ = deltavla_core::outln!(
        "train: {} episodes, {frames} frames (gap {gap}, chunk {}) from {} shard director{}",
        index.episodes.len(),
        manifest.data.chunk,
        manifest.data.shards.len(),
        if manifest.data.shards.len() == 1 {
            "y"
        } else {
            "ies"
        }
    );
    if cli.resume {
        crate::train::require_checkpoint(&manifest)?;
    }
    let report = crate::train::train(manifest, index, gap, cli.resume || cli.resume_or_start)?;
    for (stage, steps, first, last) in &report.stages {
        let _ = deltavla_core::outln!(
            "train: stage {stage}: {steps} steps, loss {first:.5} -> {last:.5}"
        );
    }
    if let Some(eval) = &report.eval {
        let _ = deltavla_core::outln!("train: eval: {eval}");
    }
    if let Some(peak) = peak_resident_mib() {
        let _ = deltavla_core::outln!("train: peak memory {peak:.1} MiB (resident set)");
    }
    Ok(())
}

/// The process's peak resident set (Linux `VmHWM`), when the system reports it.
fn peak_resident_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}
