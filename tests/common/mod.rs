//! Helpers for the end-to-end tests: run the binaries, fresh output directories, snapshots of outputs.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use deltavla_kernels::testing::fixtures::{as_usize, Consumer, Fixture, Manifest};
use deltavla_pipeline::CUSTOM_CONFIG_FILE;
use serde_json::{json, Value};

pub fn prep() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_prep"));
    command.env_remove("DELTAVLA_DEVICE");
    command
}

pub fn run_prep(args: &[&str]) -> Output {
    prep().args(args).output().expect("prep runs")
}

pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// Shards of the embedded sample in `dir/shards` (CPU engine), with `extra` arguments to `prep run`.
pub fn sample_shards(dir: &Path, extra: &[&str]) -> PathBuf {
    let shards = dir.join("shards");
    let mut args = vec![
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--engine",
        "cpu",
        "--out",
        shards.to_str().expect("a UTF-8 path"),
    ];
    args.extend_from_slice(extra);
    let made = run_prep(&args);
    assert!(made.status.success(), "{}", text(&made.stderr));
    shards
}

/// Copies the tree at `from` to `to` (a plan directory with its embedded sample, for a second run of the
/// same plan).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("a directory");
    for entry in std::fs::read_dir(from).expect("a directory").flatten() {
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).expect("a copy");
        }
    }
}

/// A new, empty directory for one test.
pub fn fresh_dir(name: &str) -> PathBuf {
    scratch_dir("e2e", name)
}

/// `$TMPDIR/deltavla-{kind}-{pid}-{name}`, new and empty. The first call of a test process also removes the
/// scratch directories that earlier test processes left (those whose process id no longer runs): the
/// directories shared by a binary's tests live as long as the process, and a failed test keeps its own for
/// inspection, so without this every `cargo test` would leave some behind until the disk fills.
fn scratch_dir(kind: &'static str, name: &str) -> PathBuf {
    assert!(
        SCRATCH_KINDS.contains(&kind),
        "scratch kind {kind} is not swept"
    );
    static SWEPT: std::sync::Once = std::sync::Once::new();
    SWEPT.call_once(remove_scratch_of_finished_runs);
    let dir = std::env::temp_dir().join(format!("deltavla-{kind}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn remove_scratch_of_finished_runs() {
    // Without procfs no process can be told to be finished; then nothing is removed.
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else {
        return;
    };
    for entry in entries.flatten() {
        let file_name = entry.file_name();
        let Some(owner) = file_name.to_str().and_then(scratch_owner) else {
            continue;
        };
        if !Path::new("/proc").join(owner.to_string()).exists() {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// The kinds of `scratch_dir` (each the second word of its directories' names).
const SCRATCH_KINDS: [&str; 2] = ["e2e", "depth"];

/// The process id in a `deltavla-{kind}-{pid}-{name}` name.
fn scratch_owner(file_name: &str) -> Option<u32> {
    let rest = file_name.strip_prefix("deltavla-")?;
    let rest = SCRATCH_KINDS
        .iter()
        .find_map(|kind| rest.strip_prefix(kind)?.strip_prefix('-'))?;
    let (pid, name) = rest.split_once('-')?;
    if name.is_empty() {
        return None;
    }
    pid.parse().ok()
}

fn collect(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let relative = path.strip_prefix(root).unwrap().display().to_string();
        if path.is_dir() {
            collect(root, &path, out);
        } else {
            out.insert(relative, std::fs::read(&path).unwrap());
        }
    }
}

/// Every output file of a run (shards, manifest, card, thumbnails), by relative path; the cache and the
/// embedded sample's own files are inputs and intermediates, not outputs.
pub fn outputs(out: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut files = BTreeMap::new();
    for part in ["shards", "thumbnails"] {
        collect(out, &out.join(part), &mut files);
    }
    for file in ["shards.json", "data-card.json", "data-card.md"] {
        if let Ok(bytes) = std::fs::read(out.join(file)) {
            files.insert(file.to_string(), without_throughput(file, bytes));
        }
    }
    files
}

/// A card file without its throughput section (this run's timings, the one part that differs between two
/// runs of the same input); other files unchanged.
pub fn without_throughput(file: &str, bytes: Vec<u8>) -> Vec<u8> {
    use deltavla_pipeline::{THROUGHPUT_HEADING, THROUGHPUT_KEY};
    if file.ends_with(".md") {
        let text = String::from_utf8(bytes).expect("the card is UTF-8");
        let at = text
            .find(THROUGHPUT_HEADING)
            .expect("the card has a throughput section");
        return text.as_bytes()[..at].to_vec();
    }
    if file == deltavla_pipeline::CARD_JSON {
        let mut card: Value = serde_json::from_slice(&bytes).expect("the card is JSON");
        let removed = card.as_object_mut().and_then(|o| o.remove(THROUGHPUT_KEY));
        assert!(removed.is_some(), "the card has no throughput section");
        return serde_json::to_vec_pretty(&card).expect("JSON");
    }
    bytes
}

pub fn assert_same_outputs(a: &Path, b: &Path) {
    let (left, right) = (outputs(a), outputs(b));
    assert!(!left.is_empty(), "{} has no outputs", a.display());
    let names = |m: &BTreeMap<String, Vec<u8>>| m.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(&left), names(&right), "different output files");
    for (name, bytes) in &left {
        assert!(
            bytes == &right[name],
            "{name} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// Python 3 with the given modules, or `None`. In CI (CI=true) a missing module is a failure, since
/// .ci/run installs them.
pub fn python_with(modules: &[&str]) -> Option<&'static str> {
    let probe = format!("import {}", modules.join(", "));
    let ok = Command::new("python3")
        .args(["-c", &probe])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        return Some("python3");
    }
    assert!(
        std::env::var("CI").map(|v| v != "true").unwrap_or(true),
        "CI must have python3 with {modules:?} (.ci/run installs them)"
    );
    eprintln!(
        "skipping: python3 with {modules:?} is not installed (pip install {})",
        modules.join(" ")
    );
    None
}

/// The reduced Depth-Anything model's `.pth` weights, copied into the pipeline's weights directories.
const DEPTH_PTH: Consumer = Consumer {
    fixture: "depth_anything_v2_tiny",
    files: &["weights_pth"],
    tensors: &[],
};
/// Only the reduced models' configs (the manifest's metadata), no file.
const DEPTH_CONFIG: Consumer = Consumer {
    fixture: "depth_anything_v2_tiny",
    files: &[],
    tensors: &[],
};
const SAM_VIT_WEIGHTS: Consumer = Consumer {
    fixture: "sam_vit_tiny",
    files: &["weights"],
    tensors: &[],
};
const TINYVIT_WEIGHTS: Consumer = Consumer {
    fixture: "mobilesam_tinyvit_tiny",
    files: &["weights"],
    tensors: &[],
};
const SAM_VIT_CONFIG: Consumer = Consumer {
    fixture: "sam_vit_tiny",
    files: &[],
    tensors: &[],
};
const TINYVIT_CONFIG: Consumer = Consumer {
    fixture: "mobilesam_tinyvit_tiny",
    files: &[],
    tensors: &[],
};
const COTRACKER_WEIGHTS: Consumer = Consumer {
    fixture: "cotracker3_offline_tiny",
    files: &["weights"],
    tensors: &[],
};

/// A weights directory holding the fixture's reduced model (its `.pth` copy) and its description, for
/// inputs of `input_size` (None: the model's native size).
pub fn tiny_weights_dir(name: &str, input_size: Option<usize>) -> PathBuf {
    let tiny = Manifest::load().fixture(&DEPTH_PTH);
    depth_weights_dir(name, &tiny.file("weights_pth"), input_size)
}

/// A weights directory holding `weights` (a checkpoint of the reduced Depth-Anything model) and the
/// description of that model from the manifest.
pub fn depth_weights_dir(name: &str, weights: &Path, input_size: Option<usize>) -> PathBuf {
    let tiny = Manifest::load().fixture(&DEPTH_CONFIG);
    let dir = scratch_dir("depth", name);
    let file_name = weights
        .file_name()
        .expect("a weights file")
        .to_str()
        .expect("utf-8");
    std::fs::copy(weights, dir.join(file_name)).expect("copy weights");
    // The model's native input side (its `img_size`) unless the caller asks for another.
    let input_size = input_size
        .unwrap_or_else(|| as_usize(&tiny.config_section("pretrained")["img_size"], "img_size"));
    std::fs::write(
        dir.join(CUSTOM_CONFIG_FILE),
        description(&tiny, file_name, input_size).to_string(),
    )
    .expect("write description");
    dir
}

fn description(tiny: &Fixture, weights: &str, input_size: usize) -> Value {
    let vit = tiny.config_section("pretrained");
    let head = tiny.config_section("depth_head");
    json!({
        "weights": weights,
        "embed_dim": vit["embed_dim"],
        "depth": vit["depth"],
        "num_heads": vit["num_heads"],
        "native_grid": as_usize(&vit["img_size"], "img_size") / as_usize(&vit["patch_size"], "patch_size"),
        "features": head["features"],
        "out_channels": head["out_channels"],
        "intermediate_layer_idx": tiny.config()["intermediate_layer_idx"],
        "input_size": input_size,
        "random_test_weights": true,
    })
}

/// Adds the fixtures' reduced SAM encoder (`vit`: `sam_vit_tiny`, `tinyvit`: `mobilesam_tinyvit_tiny`; random
/// test weights) and its `sam_encoder.json` description to `dir`.
pub fn add_tiny_sam_weights(dir: &Path, kind: &str) {
    let fixture = Manifest::load().fixture(if kind == "vit" {
        &SAM_VIT_WEIGHTS
    } else {
        &TINYVIT_WEIGHTS
    });
    let path = fixture.file("weights");
    let weights = path.file_name().expect("file").to_str().expect("utf-8");
    std::fs::copy(&path, dir.join(weights)).expect("copy weights");
    let args = &fixture.config()["args"];
    let description = if kind == "vit" {
        json!({
            "kind": "vit", "weights": weights, "img_size": args["img_size"], "embed_dim": args["embed_dim"],
            "depth": args["depth"], "num_heads": args["num_heads"], "window_size": args["window_size"],
            "global_attn_indexes": args["global_attn_indexes"], "out_chans": args["out_chans"],
            "random_test_weights": true,
        })
    } else {
        let neck: usize = fixture.config()["neck"]
            .as_str()
            .expect("neck")
            .split("Conv2d(")
            .nth(1)
            .and_then(|r| r.split(',').nth(1))
            .and_then(|n| n.trim().parse().ok())
            .expect("neck width");
        json!({
            "kind": "tinyvit", "weights": weights, "img_size": args["img_size"], "embed_dims": args["embed_dims"],
            "depths": args["depths"], "num_heads": args["num_heads"], "window_sizes": args["window_sizes"],
            "neck": neck, "random_test_weights": true,
        })
    };
    std::fs::write(
        dir.join(deltavla_pipeline::SAM_CONFIG_FILE),
        description.to_string(),
    )
    .expect("write description");
}

/// The reduced SAM encoder's output (`kind` "vit" or "tinyvit"), from the fixture manifest: (channels,
/// grid side), the grid being `img_size / 16`.
pub fn tiny_sam_features(kind: &str) -> (usize, usize) {
    let fixture = Manifest::load().fixture(if kind == "vit" {
        &SAM_VIT_CONFIG
    } else {
        &TINYVIT_CONFIG
    });
    let args = &fixture.config()["args"];
    let grid = as_usize(&args["img_size"], "img_size") / 16;
    let channels = if kind == "vit" {
        as_usize(&args["out_chans"], "out_chans")
    } else {
        fixture.config()["neck"]
            .as_str()
            .and_then(|n| n.split("Conv2d(").nth(1))
            .and_then(|r| r.split(',').nth(1))
            .and_then(|n| n.trim().parse().ok())
            .expect("neck width")
    };
    (channels, grid)
}

/// Two different pooling factors that divide `grid`: the largest divisor up to 4 (the default pool), and
/// the next smaller divisor (or the grid itself when there is none).
pub fn pools_dividing(grid: usize) -> (usize, usize) {
    let divisors: Vec<usize> = (1..=grid).filter(|d| grid.is_multiple_of(*d)).collect();
    let coarse = *divisors.iter().rev().find(|&&d| d <= 4).expect("1 divides");
    let fine = divisors
        .iter()
        .rev()
        .find(|&&d| d < coarse)
        .copied()
        .unwrap_or(grid);
    (coarse, fine)
}

/// Adds the fixtures' reduced CoTracker3 (`cotracker3_offline_tiny`, random test weights) and its
/// `cotracker3.json` description to `dir`; returns the weights' SHA-256.
pub fn add_tiny_cotracker_weights(dir: &Path) -> String {
    let fixture = Manifest::load().fixture(&COTRACKER_WEIGHTS);
    let path = fixture.file("weights");
    let weights = path.file_name().expect("file").to_str().expect("utf-8");
    let bytes = std::fs::read(&path).expect("read weights");
    std::fs::write(dir.join(weights), &bytes).expect("copy weights");
    let base = fixture.config_section("CoTrackerThreeBase");
    let former = fixture.config_section("updateformer");
    let description = json!({
        "weights": weights,
        "stride": base["stride"],
        "corr_radius": base["corr_radius"],
        "corr_levels": base["corr_levels"],
        "model_resolution": base["model_resolution"],
        "hidden_size": former["hidden_size"],
        "num_heads": former["num_heads"],
        "time_depth": former["time_depth"],
        "space_depth": former["space_depth"],
        "mlp_ratio": former["mlp_ratio"],
        "random_test_weights": true,
    });
    std::fs::write(
        dir.join(deltavla_pipeline::COTRACKER_CONFIG_FILE),
        description.to_string(),
    )
    .expect("write description");
    deltavla_core::hashing::sha256_hex(&bytes)
}

/// The first shard file (by name) a run wrote to `out/shards`.
pub fn first_shard(out: &Path) -> PathBuf {
    let mut shards: Vec<PathBuf> = std::fs::read_dir(out.join("shards"))
        .unwrap_or_else(|e| panic!("{}: {e}", out.join("shards").display()))
        .map(|entry| entry.expect("a directory entry").path())
        .collect();
    shards.sort();
    shards.into_iter().next().expect("a shard")
}

/// The data card a run wrote to `out`, as JSON.
pub fn read_card(out: &Path) -> Value {
    let path = out.join(deltavla_pipeline::CARD_JSON);
    serde_json::from_slice(&std::fs::read(&path).expect("read the card")).expect("the card is JSON")
}

/// The card's record of stage `name`.
pub fn stage_record<'a>(card: &'a Value, name: &str) -> &'a Value {
    card["stages"]
        .as_array()
        .and_then(|stages| stages.iter().find(|s| s["name"] == name))
        .unwrap_or_else(|| panic!("the card has no stage {name}"))
}

/// A stdout whose reader has already gone: every write to it fails with a broken pipe, as in
/// `prep inspect DIR | head` once `head` has its lines.
pub fn closed_stdout() -> std::process::Stdio {
    let (reader, writer) = std::io::pipe().expect("a pipe");
    drop(reader);
    writer.into()
}

/// Runs `command` with a closed stdout and asserts it stopped quietly: success, no panic, no backtrace.
pub fn assert_quiet_on_closed_stdout(mut command: Command, what: &str) {
    let out = command
        .stdout(closed_stdout())
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("the binary runs");
    let stderr = text(&out.stderr);
    assert!(
        out.status.success() && !stderr.contains("panicked") && !stderr.contains("Broken pipe"),
        "{what} with its stdout closed: {:?}\n{stderr}",
        out.status
    );
}
