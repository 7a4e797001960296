//! `train lora-merge` end to end: a Hugging Face sharded bf16 checkpoint (the `openvla_tiny` fixture
//! weights, sharded by the `safetensors` library) and PEFT-layout adapters written by numpy are merged
//! into a new directory, which numpy then checks: every adapted weight is `W + (α/r)·B A` rounded to bf16,
//! every other tensor and file is unchanged. Bad arguments exit non-zero naming the problem.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::Path;
use std::process::Command;

use common::{fresh_dir, python_with, text};
use deltavla_kernels::testing::fixtures::{Consumer, Manifest};

const WEIGHTS: Consumer = Consumer {
    fixture: "openvla_tiny",
    files: &["weights"],
    tensors: &[],
};

fn script(python: &str, name: &str, args: &[&Path], extra: &[&str]) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/python")
        .join(name);
    let out = Command::new(python)
        .arg(path)
        .args(args)
        .args(extra)
        .output()
        .unwrap();
    assert!(out.status.success(), "{name}: {}", text(&out.stderr));
    text(&out.stdout).trim().to_string()
}

/// Every file of a directory by name.
fn files(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let path = e.unwrap().path();
            (path.display().to_string(), std::fs::read(&path).unwrap())
        })
        .collect()
}

fn merge(base: &Path, adapters: &Path, out: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_train"))
        .args(["lora-merge", "--base"])
        .arg(base)
        .arg("--adapters")
        .arg(adapters)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn lora_merge_folds_peft_adapters_into_a_sharded_bf16_checkpoint() {
    let Some(python) = python_with(&["safetensors", "ml_dtypes", "numpy"]) else {
        return;
    };
    let fixture = Manifest::load().fixture(&WEIGHTS);
    let dir = fresh_dir("lora-merge");
    let base = dir.join("base");
    script(
        python,
        "hf_shard.py",
        &[&fixture.file("weights"), &base],
        &["--shards", "2", "--dtype", "bf16"],
    );
    std::fs::write(base.join("config.json"), br#"{"model_type": "openvla"}"#).unwrap();
    let adapters = dir.join("adapters");
    let count: usize = script(
        python,
        "make_peft_adapters.py",
        &[&base, &adapters],
        &["--rank", "4", "--alpha", "16"],
    )
    .parse()
    .unwrap();
    let merged = dir.join("merged");
    let out = merge(&base, &adapters, &merged);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        text(&out.stdout).contains(&format!("{count} adapted weights merged")),
        "{}",
        text(&out.stdout)
    );
    let summary: serde_json::Value = serde_json::from_str(&script(
        python,
        "check_lora_merge.py",
        &[&base, &adapters, &merged],
        &[],
    ))
    .unwrap();
    assert_eq!(summary["adapted"].as_u64(), Some(count as u64), "{summary}");
    assert!(summary["unchanged"].as_u64().unwrap() > 0, "{summary}");
    assert_eq!(
        std::fs::read(merged.join("config.json")).unwrap(),
        std::fs::read(base.join("config.json")).unwrap()
    );
    // Merging again into the same directory writes the same bytes.
    let first = files(&merged);
    assert!(merge(&base, &adapters, &merged).status.success());
    assert_eq!(files(&merged), first, "a second merge wrote other bytes");
    // The base directory as the output, and a missing adapter directory: refused, naming the problem.
    let out = merge(&base, &adapters, &base);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("must not be the base directory"),
        "{}",
        text(&out.stderr)
    );
    let out = merge(&base, &dir.join("nowhere"), &dir.join("other"));
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("adapter_config.json"),
        "{}",
        text(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
