//! Command-line interface of `train`.

use std::path::PathBuf;

use clap::Parser;

use crate::data::DatasetIndex;
use crate::manifest::Manifest;

#[derive(Debug, Parser)]
#[command(
    name = "train",
    version,
    about = "Train the ΔVLA policy (PWKE → LWVQ → policy with CV-Atten) on shards written by `prep`",
    long_about = "Train the ΔVLA policy on shards written by `prep`.\n\n\
                  One TOML manifest per experiment names the shard directories, model sizes, the stage to run \
                  (pwke, lwvq, policy, or all three in order), optimiser, steps, seed, backend (cpu or wgpu), \
                  and checkpoint/log directories. See manifests/ for examples."
)]
pub struct Cli {
    /// Experiment manifest (TOML), e.g. manifests/tiny.toml.
    #[arg(long)]
    pub manifest: PathBuf,
    /// Continue from the latest checkpoint in the manifest's checkpoint directory (an error when there
    /// is none: a typo in the directory must not silently start over).
    #[arg(long, conflicts_with = "resume_or_start")]
    pub resume: bool,
    /// Continue from the latest checkpoint when there is one, else start from the beginning.
    #[arg(long)]
    pub resume_or_start: bool,
    /// Say more (-v: debug notes, -vv: everything).
    #[arg(short, long, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// Say only warnings and errors.
    #[arg(short, long)]
    pub quiet: bool,
}

/// Runs `train`. Its stdout lines are notes about a job whose product is files: a closed stdout does not
/// stop the training (unlike `prep inspect`, whose product is its output).
pub fn main_with(cli: Cli) -> anyhow::Result<()> {
    let manifest = Manifest::load(&cli.manifest)?;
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
