//! Command-line interface of `train`.

use std::path::PathBuf;

use clap::Parser;

use crate::loader::Dataset;
use crate::manifest::Manifest;
use crate::shards::load_shard_dirs;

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
    /// Continue from the latest checkpoint in the manifest's checkpoint directory.
    #[arg(long)]
    pub resume: bool,
    /// Say more (-v: debug notes, -vv: everything).
    #[arg(short, long, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// Say only warnings and errors.
    #[arg(short, long)]
    pub quiet: bool,
}

pub fn main_with(cli: Cli) -> anyhow::Result<()> {
    let manifest = Manifest::load(&cli.manifest)?;
    let (episodes, labels) = load_shard_dirs(&manifest.data.shards, manifest.data.image_size)?;
    let gap = match manifest.data.gap {
        Some(gap) => gap,
        None => episodes.iter().find_map(|e| e.motion_gap).unwrap_or(3),
    };
    let dataset = Dataset::new(episodes, gap, manifest.data.chunk);
    println!(
        "train: {} episodes, {} samples (gap {gap}, chunk {}) from {} shard director{}",
        dataset.episodes.len(),
        dataset.samples.len(),
        manifest.data.chunk,
        manifest.data.shards.len(),
        if manifest.data.shards.len() == 1 {
            "y"
        } else {
            "ies"
        }
    );
    let report = crate::train::train(
        manifest,
        dataset.episodes.as_ref().clone(),
        labels,
        gap,
        cli.resume,
    )?;
    for (stage, steps, first, last) in &report.stages {
        println!("train: stage {stage}: {steps} steps, loss {first:.5} -> {last:.5}");
    }
    if let Some(eval) = &report.eval {
        println!("train: eval: {eval}");
    }
    Ok(())
}
