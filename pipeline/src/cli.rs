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
        Command::Run(args) => crate::run::run(&args),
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
