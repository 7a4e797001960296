//! What the label-model benchmarks share: running a PyTorch reference script, reading their flags.

use std::process::Command;

/// Runs `script` with `python3 -c` and parses the rate it prints, or `None` when it fails (torch or the
/// reference code not importable). The reference runs under the heap policy our side runs under
/// (`deltavla_core::host_memory`, which every benchmark sets first), unless `glibc_defaults`.
pub fn python_rate(script: &str, glibc_defaults: bool) -> Option<f64> {
    let mut python = Command::new("python3");
    python.arg("-c").arg(script);
    if !glibc_defaults {
        python.env(
            "GLIBC_TUNABLES",
            deltavla_core::host_memory::glibc_tunables(),
        );
    }
    let output = python.output().ok()?;
    if !output.status.success() {
        return None;
    }
    String::from_utf8_lossy(&output.stdout).trim().parse().ok()
}

/// Whether the PyTorch reference should run with glibc's default heap policy instead of ours
/// (`--reference-glibc-defaults`: the ratio a user of plain PyTorch scripts sees).
pub fn reference_glibc_defaults(args: &[String]) -> bool {
    args.iter().any(|a| a == "--reference-glibc-defaults")
}

/// The number after `flag` on the command line, or `default`.
pub fn number_after(args: &[String], flag: &str, default: usize) -> usize {
    args.iter()
        .skip_while(|a| *a != flag)
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}
