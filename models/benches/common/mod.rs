//! What the label-model benchmarks share: running a PyTorch reference script, reading their flags.

use std::process::Command;

/// Runs `script` with `python3 -c` and parses the rate it prints, or `None` when it fails (torch or the
/// reference code not importable).
pub fn python_rate(script: &str) -> Option<f64> {
    let output = Command::new("python3")
        .arg("-c")
        .arg(script)
        .output()
        .ok()?;
    if !output.status.success() {
        return None;
    }
    String::from_utf8_lossy(&output.stdout).trim().parse().ok()
}

/// The number after `flag` on the command line, or `default`.
pub fn number_after(args: &[String], flag: &str, default: usize) -> usize {
    args.iter()
        .skip_while(|a| *a != flag)
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}
