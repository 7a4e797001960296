//! `prep`: see `prep --help`. All logic is in the `deltavla-pipeline` crate.

use clap::Parser;

fn main() -> std::process::ExitCode {
    // Panics inside guarded calls into other parsers are reported as errors, not printed.
    deltavla_core::foreign::install_panic_hook();
    // Freed tensor memory is kept for the next frame instead of being paged in again (host_memory.rs).
    deltavla_core::host_memory::keep_freed_memory();
    let cli = deltavla_pipeline::cli::Cli::parse();
    deltavla_core::logging::init(
        "prep",
        deltavla_core::logging::level(cli.verbose, cli.quiet),
    );
    match deltavla_pipeline::cli::main_with(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // The reader of our stdout went away (`… | head`): it has what it wanted.
        Err(err) if err.chain().any(deltavla_core::output::is_broken_pipe) => {
            std::process::ExitCode::SUCCESS
        }
        Err(err) => {
            eprintln!("prep: error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
