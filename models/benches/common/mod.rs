//! What the label-model benchmarks share: running a PyTorch reference script.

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
