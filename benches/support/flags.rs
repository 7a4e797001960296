//! Command-line flags of the benches: `--name N` after `cargo bench … --`.

/// The value of `--name N`, or `default` when it is absent or not a number.
pub fn flag(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}
