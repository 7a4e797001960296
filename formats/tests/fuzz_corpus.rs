//! The fuzz targets on stable, in CI: every seed (`fuzz/seeds/`, written by `fuzz/make_seeds.py` from the
//! foreign writers' test data) and every input a fuzzer once crashed on (`fuzz/regressions/`) goes through
//! its target's body, which must return. The long runs are `cargo +nightly fuzz run NAME` (see the README).

use std::path::{Path, PathBuf};

use deltavla_formats::fuzz_targets::TARGETS;

fn inputs(dir: &Path) -> Vec<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    found.sort();
    found
}

#[test]
fn every_fuzz_target_returns_on_its_seeds_and_past_crashes() {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let fixtures = std::env::var_os("FIXTURES_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures"));
    for (name, target) in TARGETS {
        let mut all = inputs(&fuzz.join("seeds").join(name));
        if *name == "pytorch_checkpoint" {
            // PyTorch's own files: the fixtures' checkpoints.
            all.extend(
                inputs(&fixtures)
                    .into_iter()
                    .filter(|p| p.extension().is_some_and(|e| e == "pth")),
            );
        }
        assert!(
            !all.is_empty(),
            "{name}: no seeds (run python3 fuzz/make_seeds.py)"
        );
        let regressions = inputs(&fuzz.join("regressions").join(name));
        for input in all.iter().chain(&regressions) {
            let bytes = std::fs::read(input).unwrap_or_else(|e| panic!("{}: {e}", input.display()));
            target(&bytes);
        }
        println!(
            "{name}: {} seeds, {} past crashes replayed",
            all.len(),
            regressions.len()
        );
    }
}
