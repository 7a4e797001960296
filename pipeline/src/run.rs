//! `prep run`: the staged job. The stages themselves land with the `prep run` issue; until then this opens the
//! device the job would use and prints the plan, so the command and its flags can be tried end to end.

use crate::cli::RunArgs;
use deltavla_kernels::GpuDevice;

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let gpu = GpuDevice::open(&args.device.options()?)?;
    let source = match &args.source {
        Some(dir) => dir.display().to_string(),
        None => "embedded synthetic LIBERO-like sample".to_string(),
    };
    println!("prep run --dataset {:?}", args.dataset);
    println!("  source : {source}");
    println!("  device : {}", gpu.describe());
    println!("  out    : {}", args.out.display());
    println!(
        "  weights: {}",
        args.weights
            .as_ref()
            .map(|w| w.display().to_string())
            .unwrap_or_else(|| "none (model label stages will be skipped)".into())
    );
    println!("  plan   : ingest → GPU preprocessing (WGSL) → motion masks → depth → semantics → Parquet shards + data card");
    println!(
        "not implemented yet: the stages above land with the `prep run` work; nothing was written."
    );
    Ok(())
}
