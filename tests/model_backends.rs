//! Where the kernels and the label models run must not change the labels beyond a stated tolerance.
//!
//! The embedded sample is labelled three times with the fixtures' reduced Depth-Anything V2 and SAM ViT
//! (random test weights): `--engine cpu --model-backend flex` (CPU references, Burn's CPU
//! backend), `--engine wgpu --model-backend flex` (WGSL preprocessing, Burn's CPU backend) and `--engine wgpu
//! --model-backend wgpu` (everything on the wgpu adapter: lavapipe in CI; both models' inputs are then
//! computed on Burn's device). The depth and semantics columns of the two wgpu runs are compared with the
//! CPU run's by numpy's allclose rule, `|x − ref| ≤ atol + rtol·|ref|`, with `rtol = 2e-3` and
//! `atol = 2e-3 · max|ref|` of the column: the columns are stored as f16 (one step is 4.9e-4 relative), and
//! the preprocessing engines differ at f32 rounding (the WGSL kernels in f32, the CPU references in f64), so
//! a value may land one or two f16 steps away. Measured on lavapipe: depth 5.7e-4 of max|ref| (one f16 step),
//! semantics 6.9e-5. The measured differences are printed.
//! CoTracker3 is left out here only for time (its reduced model tracks at 0.5 frames/s on Flex and far slower
//! on lavapipe): its wgpu path is checked against the fixtures by `--test cotracker_offline_parity` on both
//! backends.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use arrow_array::{Array, FixedSizeListArray, Float16Array, Float32Array};
use deltavla_core::schema::column::{DEPTH, SEMANTICS};

/// Every value of each compared column, over all shards in file-name order (rows in file order).
fn label_columns(out: &Path) -> BTreeMap<&'static str, Vec<f32>> {
    let mut shards: Vec<_> = std::fs::read_dir(out.join("shards"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    shards.sort();
    let mut columns: BTreeMap<&'static str, Vec<f32>> = BTreeMap::new();
    for shard in shards {
        let file = std::fs::File::open(&shard).unwrap();
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap()
            .build()
            .unwrap();
        for batch in reader {
            let batch = batch.unwrap();
            for name in [DEPTH, SEMANTICS] {
                let column = batch
                    .column_by_name(name)
                    .unwrap_or_else(|| panic!("{} has no column {name}", shard.display()));
                let values = column
                    .as_any()
                    .downcast_ref::<FixedSizeListArray>()
                    .unwrap_or_else(|| panic!("{name} is not a fixed-size list"))
                    .values()
                    .clone();
                let out = columns.entry(name).or_default();
                if let Some(v) = values.as_any().downcast_ref::<Float16Array>() {
                    out.extend((0..v.len()).map(|i| v.value(i).to_f32()));
                } else if let Some(v) = values.as_any().downcast_ref::<Float32Array>() {
                    out.extend(v.values().iter().copied());
                } else {
                    panic!("{name}: neither f16 nor f32 values");
                }
            }
        }
    }
    columns
}

/// Labels the embedded sample into `out` with the models in `weights`.
fn label(out: &Path, weights: &Path, engine: &str, model_backend: &str) {
    let output = common::run_prep(&[
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--engine",
        engine,
        "--model-backend",
        model_backend,
        "--device",
        "cpu",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        output.status.success(),
        "prep --engine {engine} --model-backend {model_backend} failed:\n{}",
        common::text(&output.stderr)
    );
}

/// Asserts `ours` matches `reference` column by column within the tolerance above.
fn assert_columns_close(
    what: &str,
    ours: &BTreeMap<&'static str, Vec<f32>>,
    reference: &BTreeMap<&'static str, Vec<f32>>,
) {
    const RTOL: f32 = 2e-3;
    for (name, expected) in reference {
        let got = &ours[name];
        assert_eq!(
            got.len(),
            expected.len(),
            "{what}: {name} has another length"
        );
        let scale = expected.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name} is all zeros: nothing is compared");
        let atol = 2e-3 * scale;
        let mut worst = 0f32;
        for (i, (g, e)) in got.iter().zip(expected).enumerate() {
            let diff = (g - e).abs();
            worst = worst.max(diff);
            assert!(
                diff <= atol + RTOL * e.abs(),
                "{what}: {name}[{i}] = {g}, reference {e} (atol {atol}, rtol {RTOL})"
            );
        }
        println!(
            "{what}: {name} max |Δ| {worst:.3e} ({:.3e} of max |ref| {scale:.3e})",
            worst / scale
        );
    }
}

#[test]
fn label_columns_agree_across_engines_and_model_backends() {
    let weights = common::tiny_weights_dir("backends", None);
    common::add_tiny_sam_weights(&weights, "vit");
    let root = common::fresh_dir("model-backends");
    let (cpu, wgpu_flex, wgpu_wgpu) = (root.join("cpu"), root.join("wgpu-flex"), root.join("wgpu"));
    label(&cpu, &weights, "cpu", "flex");
    label(&wgpu_flex, &weights, "wgpu", "flex");
    label(&wgpu_wgpu, &weights, "wgpu", "wgpu");

    let reference = label_columns(&cpu);
    assert_columns_close(
        "--engine wgpu --model-backend flex",
        &label_columns(&wgpu_flex),
        &reference,
    );
    assert_columns_close(
        "--engine wgpu --model-backend wgpu",
        &label_columns(&wgpu_wgpu),
        &reference,
    );

    // Each card says where every model ran, and the throughput section names the same device.
    for (out, expected) in [
        (&cpu, "burn-flex"),
        (&wgpu_flex, "burn-flex"),
        (&wgpu_wgpu, "burn-wgpu"),
    ] {
        let card = common::read_card(out);
        for stage in ["depth", "semantics"] {
            let device = common::stage_record(&card, stage)["params"]["model_device"]
                .as_str()
                .unwrap_or_else(|| panic!("{stage} records no model_device"))
                .to_string();
            assert!(
                device.starts_with(expected),
                "{stage} ran on {device}, expected {expected}"
            );
            let record = card[deltavla_pipeline::THROUGHPUT_KEY]["stages"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| r["stage"] == stage)
                .unwrap_or_else(|| panic!("no throughput record for {stage}"));
            assert_eq!(record["device"], device.as_str());
            assert_eq!(record["frames_computed"], card["frames"], "{record}");
            assert!(
                record["frames_per_second"].as_f64().unwrap() > 0.0,
                "{record}"
            );
        }
    }
    // With the models on wgpu, both models' inputs are computed on their device (no host round trip);
    // with the models on Flex, the engine preprocesses.
    for (out, expected) in [
        (&wgpu_wgpu, "the model's device (Burn op)"),
        (&wgpu_flex, "the engine"),
    ] {
        let card = common::read_card(out);
        for stage in ["depth", "semantics"] {
            assert_eq!(
                common::stage_record(&card, stage)["params"]["preprocessing_on"],
                expected,
                "{stage} in {}",
                out.display()
            );
        }
    }
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&weights);
}

/// The models cannot run on wgpu without the wgpu engine (whose adapter they would share): a clear error.
#[test]
fn model_backend_wgpu_without_the_wgpu_engine_is_refused() {
    let root = common::fresh_dir("model-backend-refused");
    let output = common::run_prep(&[
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--engine",
        "cpu",
        "--model-backend",
        "wgpu",
        "--out",
        root.join("out").to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    let stderr = common::text(&output.stderr);
    assert!(
        stderr.contains("--model-backend wgpu needs --engine wgpu"),
        "{stderr}"
    );
    assert!(!root.join("out").join("shards.json").exists());
    let _ = std::fs::remove_dir_all(&root);
}
