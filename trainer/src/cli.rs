//! Command-line interface of `train`.

use std::path::PathBuf;

use clap::Parser;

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
}

pub fn main_with(cli: Cli) -> anyhow::Result<()> {
    if !cli.manifest.is_file() {
        anyhow::bail!(
            "manifest {} does not exist or is not a file",
            cli.manifest.display()
        );
    }
    anyhow::bail!(
        "the trainer is not implemented yet; {} was not read. It lands with the `train --manifest` work.",
        cli.manifest.display()
    )
}
