//! `train`: see `train --help`. All logic is in the `deltavla-trainer` crate.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = deltavla_trainer::cli::Cli::parse();
    deltavla_core::logging::init(
        "train",
        deltavla_core::logging::level(cli.verbose, cli.quiet),
    );
    match deltavla_trainer::cli::main_with(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("train: error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
