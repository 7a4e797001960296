//! The model-label stages (depth, semantics).
//!
//! Parity: the stage's whole path — u8 RGB frame → preprocessing kernel → Burn Depth-Anything V2 → bilinear
//! (align_corners) back to the frame size — against the reference `infer_image` on the fixture pictures
//! (`depth_anything_v2_preprocess`, reduced model `depth_anything_v2_tiny`), on both kernel engines. The model
//! is described to the stage by `depth_anything_v2.json`, the file a user writes for a reduced model.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::Path;

use common::{depth_weights_dir, tiny_weights_dir};
use deltavla_kernels::testing::fixtures::{as_usize, Consumer, Manifest};
use deltavla_kernels::testing::{assert_close, shared_gpu};
use deltavla_kernels::{Engine, FrameBatch};
use deltavla_pipeline::DepthStage;
use serde_json::{json, Value};

/// The depth stage on every picture of the preprocessing fixture, with the weights that fixture names,
/// against the reference `infer_image` at the picture's size.
const INFER_IMAGE: Consumer = Consumer {
    fixture: "depth_anything_v2_preprocess",
    files: &["io", "weights"],
    tensors: &["*_image_rgb_u8", "*_depth_original_res"],
};
/// The pictures of that fixture (the first one becomes an input file).
const A_PICTURE: Consumer = Consumer {
    fixture: "depth_anything_v2_preprocess",
    files: &["io"],
    tensors: &["*_image_rgb_u8"],
};

fn check(engine: Engine<'_>) {
    let fixture = Manifest::load().fixture(&INFER_IMAGE);
    let cases = fixture.config()["cases"].as_array().expect("cases");
    assert!(!cases.is_empty(), "the fixture lists no case");
    let engine_label = if matches!(engine, Engine::CpuReference) {
        "cpu"
    } else {
        "wgpu"
    };
    let io = fixture.tensors("io");
    for spec in cases {
        let case = spec["name"].as_str().expect("case name");
        let input_size = as_usize(&spec["input_size"], "input_size");
        let dir = depth_weights_dir(
            &format!("{case}-{engine_label}"),
            &fixture.file("weights"),
            Some(input_size),
        );
        let stage =
            DepthStage::from_weights_dir(&dir, burn::tensor::Device::flex(), "burn-flex (CPU)")
                .expect("load")
                .expect("weights found");
        assert!(stage.random_test_weights());
        let image = io.u8(&format!("{case}_image_rgb_u8"));
        let (h, w) = (image.shape[0], image.shape[1]);
        let batch = FrameBatch::new("depth parity", 1, h, w, &image.data).expect("batch");
        let depth = stage.depth_of(engine, &batch).expect("depth");
        let name = format!("{case}_depth_original_res");
        let expected = io.f32(&name);
        assert_eq!(expected.shape, vec![h, w]);
        assert_close(
            &format!("{} {name}", engine.name()),
            &depth,
            &expected.data,
            fixture.tolerance(&name),
        );
        let _ = std::fs::remove_dir_all(Path::new(&dir));
    }
}

#[test]
fn depth_stage_parity_infer_image_cpu_reference() {
    check(Engine::CpuReference);
}

#[test]
fn depth_stage_parity_infer_image_wgpu() {
    check(Engine::Wgpu(shared_gpu()));
}

/// `prep run --weights DIR` with the reduced model: a depth column of f16 frames at the camera's size,
/// marked as random test weights in the shard metadata and the card; reruns are no-ops and the bytes do not
/// depend on --jobs; without weights the card says the stage was skipped and why.
#[test]
fn prep_run_with_model_weights_writes_marked_depth_and_semantics_columns() {
    use arrow_array::{Array, FixedSizeListArray};
    let weights = tiny_weights_dir("e2e", None);
    common::add_tiny_sam_weights(&weights, "vit");
    // The reduced encoder's output grid, and pools that divide it (read from the fixture manifest).
    let (channels, grid) = common::tiny_sam_features("vit");
    let (pool, finer_pool) = common::pools_dividing(grid);
    let (pool_arg, finer_arg) = (pool.to_string(), finer_pool.to_string());
    let root = common::fresh_dir("depth-e2e");
    let run = |out: &Path, jobs: &str| {
        let output = common::run_prep(&[
            "run",
            "--dataset",
            "libero",
            "--engine",
            "cpu",
            "--quiet",
            "--semantics-pool",
            &pool_arg,
            "--jobs",
            jobs,
            "--weights",
            weights.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            output.status.success(),
            "prep failed:\n{}",
            common::text(&output.stderr)
        );
        (common::text(&output.stdout), common::text(&output.stderr))
    };
    let (a, b) = (root.join("a"), root.join("b"));
    let (_, stderr) = run(&a, "1");
    assert!(
        stderr.contains("RANDOM TEST WEIGHTS"),
        "no warning:\n{stderr}"
    );
    run(&b, "3");
    assert_eq!(
        common::outputs(&a),
        common::outputs(&b),
        "outputs depend on --jobs"
    );
    let (stdout, _) = run(&a, "2");
    assert!(stdout.contains("up to date"), "{stdout}");

    let shard = common::first_shard(&a);
    let file = std::fs::File::open(&shard).unwrap();
    let builder =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    let metadata = builder.schema().metadata().clone();
    let columns: Value = serde_json::from_str(&metadata["deltavla.label_columns"]).unwrap();
    let depth_meta = &columns["depth"];
    assert_eq!(depth_meta["element"], "f16", "{depth_meta}");
    assert_eq!(depth_meta["shape_per_frame"], json!([128, 128]));
    assert!(
        depth_meta["meaning"]
            .as_str()
            .unwrap()
            .contains("RANDOM TEST WEIGHTS"),
        "{depth_meta}"
    );
    assert_eq!(
        depth_meta["provenance"]["licence"],
        "random test weights, not a label"
    );
    assert_eq!(
        depth_meta["provenance"]["weights_sha256"]
            .as_str()
            .unwrap()
            .len(),
        64
    );
    let batch = builder.build().unwrap().next().unwrap().unwrap();
    let depth = batch.column_by_name("depth").unwrap();
    let list = depth.as_any().downcast_ref::<FixedSizeListArray>().unwrap();
    assert_eq!(list.value_length(), 128 * 128);
    let values = list
        .values()
        .as_any()
        .downcast_ref::<arrow_array::Float16Array>()
        .unwrap();
    let finite = (0..values.len()).all(|i| values.value(i).to_f32().is_finite());
    let positive = (0..values.len())
        .filter(|&i| values.value(i).to_f32() > 0.0)
        .count();
    assert!(finite, "non-finite depth");
    assert!(
        positive > 0 && positive < values.len(),
        "depth is constant: {positive} of {} positive",
        values.len()
    );

    let semantics_meta = &columns["semantics"];
    assert_eq!(semantics_meta["element"], "f16", "{semantics_meta}");
    let side = grid / pool;
    assert_eq!(
        semantics_meta["shape_per_frame"],
        json!([channels, side, side])
    );
    assert_eq!(
        semantics_meta["provenance"]["licence"],
        "random test weights, not a label"
    );
    let semantics = batch.column_by_name("semantics").unwrap();
    let list = semantics
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .unwrap();
    assert_eq!(list.value_length() as usize, channels * side * side);
    let values = list
        .values()
        .as_any()
        .downcast_ref::<arrow_array::Float16Array>()
        .unwrap();
    let distinct: std::collections::BTreeSet<u16> = (0..values.len())
        .map(|i| values.value(i).to_bits())
        .collect();
    assert!(
        distinct.len() > values.len() / 8,
        "semantic features are nearly constant"
    );
    let stored: Vec<f32> = (0..values.len())
        .map(|i| values.value(i).to_f32())
        .collect();
    assert_semantics_match_the_reference(&batch, &weights, pool, &stored);

    let card = common::read_card(&a);
    let depth_stage = common::stage_record(&card, "depth");
    assert_eq!(depth_stage["status"], "ran", "{depth_stage}");
    assert_eq!(depth_stage["params"]["random_test_weights"], true);
    let semantics_stage = common::stage_record(&card, "semantics");
    assert_eq!(semantics_stage["status"], "ran", "{semantics_stage}");
    assert_eq!(semantics_stage["params"]["pool"], pool);
    let markdown = std::fs::read_to_string(a.join("data-card.md")).unwrap();
    assert!(
        markdown.contains("random test weights, not a label"),
        "card does not say so"
    );

    // Pooling and precision are parameters: a finer pool and f32, recorded in the card.
    let d = root.join("d");
    let output = common::run_prep(&[
        "run",
        "--dataset",
        "libero",
        "--engine",
        "cpu",
        "--quiet",
        "--semantics-pool",
        &finer_arg,
        "--semantics-precision",
        "f32",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "{}", common::text(&output.stderr));
    let card = common::read_card(&d);
    let semantics_stage = common::stage_record(&card, "semantics");
    assert_eq!(semantics_stage["params"]["pool"], finer_pool);
    assert_eq!(semantics_stage["params"]["storage"], "f32");
    assert_eq!(
        card["columns"]["semantics"]["shape_per_frame"],
        json!([channels, grid / finer_pool, grid / finer_pool]),
        "{}",
        card["columns"]
    );
    assert_eq!(card["columns"]["semantics"]["element"], "f32");

    // An empty weights directory: the stage is skipped and the card says why.
    let empty = root.join("no-weights");
    std::fs::create_dir_all(&empty).unwrap();
    let c = root.join("c");
    let output = common::run_prep(&[
        "run",
        "--dataset",
        "libero",
        "--engine",
        "cpu",
        "--quiet",
        "--weights",
        empty.to_str().unwrap(),
        "--out",
        c.to_str().unwrap(),
    ]);
    assert!(output.status.success());
    let card = common::read_card(&c);
    let depth_stage = common::stage_record(&card, "depth");
    assert_eq!(depth_stage["status"], "skipped");
    assert!(
        depth_stage["reason"]
            .as_str()
            .unwrap()
            .contains("no Depth-Anything V2 weights"),
        "{depth_stage}"
    );
    let semantics_stage = common::stage_record(&card, "semantics");
    assert_eq!(semantics_stage["status"], "skipped");
    assert!(
        semantics_stage["reason"]
            .as_str()
            .unwrap()
            .contains("no SAM weights"),
        "{semantics_stage}"
    );
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&weights);
}

/// The semantics column end to end against an independent computation: the shard's own frames, the SAM
/// preprocessing's CPU reference (itself checked against Pillow in `preprocess_reference.rs`), the encoder
/// loaded from the same weights directory on Flex, and `pool`×`pool` average pooling written here in f64.
/// The stored values are f16, so they may differ by half an f16 step (2⁻¹¹ relative) plus the f32 pooling's
/// rounding.
fn assert_semantics_match_the_reference(
    batch: &arrow_array::RecordBatch,
    weights: &Path,
    pool: usize,
    stored: &[f32],
) {
    use arrow_array::{Array, BinaryArray};
    use burn::tensor::{Tensor, TensorData};
    use deltavla_kernels::preprocess::SamPreprocess;

    let column = deltavla_core::schema::column::image(deltavla_core::schema::camera::MAIN);
    let images = batch.column_by_name(&column).expect("main camera column");
    let bytes = images
        .as_any()
        .downcast_ref::<BinaryArray>()
        .expect("PNG bytes");
    let device = burn::tensor::Device::flex();
    let located = deltavla_models::load_sam_encoder(weights, &device)
        .expect("load")
        .expect("weights found");
    let mut expected = Vec::with_capacity(stored.len());
    for row in 0..bytes.len() {
        let frame = image::load_from_memory(bytes.value(row))
            .expect("png")
            .to_rgb8();
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        let frames =
            FrameBatch::new("semantics reference", 1, h, w, frame.as_raw()).expect("batch");
        let prepared = SamPreprocess::with_target_length(located.img_size)
            .run(Engine::CpuReference, &frames)
            .expect("preprocess");
        let planes = &prepared.tensor;
        let input = Tensor::<4>::from_data(
            TensorData::new(
                planes.data.clone(),
                [1, planes.channels, planes.height, planes.width],
            ),
            &device,
        );
        let features = located.encoder.forward(input);
        let [_, channels, grid, _] = features.dims();
        let values: Vec<f32> = features.into_data().try_into_vec::<f32>().expect("f32");
        let side = grid / pool;
        for c in 0..channels {
            for py in 0..side {
                for px in 0..side {
                    let mut sum = 0f64;
                    for y in py * pool..(py + 1) * pool {
                        for x in px * pool..(px + 1) * pool {
                            sum += f64::from(values[(c * grid + y) * grid + x]);
                        }
                    }
                    expected.push(sum / (pool * pool) as f64);
                }
            }
        }
    }
    assert_eq!(stored.len(), expected.len(), "semantics values per shard");
    let worst = stored
        .iter()
        .zip(&expected)
        .map(|(&s, &e)| (f64::from(s) - e).abs() / (1e-4 + e.abs() * 2f64.powi(-11)))
        .fold(0f64, f64::max);
    assert!(
        worst <= 1.0,
        "semantics column differs from the reference by {worst:.2}× the f16 tolerance"
    );
}

/// `prep infer depth` writes a colour-mapped PNG of the image's size; a corrupt official checkpoint is
/// refused with an error naming it.
#[test]
fn prep_infer_depth_writes_a_png_and_rejects_a_corrupt_checkpoint() {
    let weights = tiny_weights_dir("infer", None);
    let root = common::fresh_dir("depth-infer");
    let fixture = Manifest::load().fixture(&A_PICTURE);
    let io = fixture.tensors("io");
    let pictures: Vec<_> = (fixture.tensor_names().iter())
        .filter(|n| n.ends_with("_image_rgb_u8"))
        .map(|n| io.u8(n))
        .collect();
    let image = pictures.first().expect("a picture");
    let (h, w) = (image.shape[0] as u32, image.shape[1] as u32);
    let input = root.join("in.png");
    image::save_buffer(&input, &image.data, w, h, image::ExtendedColorType::Rgb8).unwrap();
    let out = root.join("depth.png");
    let output = common::run_prep(&[
        "infer",
        "depth",
        "--weights",
        weights.to_str().unwrap(),
        "--image",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "{}", common::text(&output.stderr));
    let written = image::open(&out).unwrap().to_rgb8();
    assert_eq!((written.width(), written.height()), (w, h));
    let distinct: std::collections::BTreeSet<[u8; 3]> = written.pixels().map(|p| p.0).collect();
    assert!(
        distinct.len() > 16,
        "the depth image is nearly flat ({} colours)",
        distinct.len()
    );

    let corrupt = root.join("depth_anything_v2_vits.pth");
    std::fs::write(&corrupt, b"PK\x03\x04 truncated").unwrap();
    let output = common::run_prep(&[
        "infer",
        "depth",
        "--weights",
        corrupt.to_str().unwrap(),
        "--image",
        input.to_str().unwrap(),
        "--out",
        root.join("x.png").to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    let stderr = common::text(&output.stderr);
    assert!(stderr.contains("depth_anything_v2_vits.pth"), "{stderr}");
    assert!(!root.join("x.png").exists());
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&weights);
}

/// MobileSAM's TinyViT, described by `sam_encoder.json`, drives the semantics stage on both kernel engines:
/// pooled features of the right shape, identical from the two preprocessing engines (the SAM resize is
/// bit-exact), and different for different frames.
#[test]
fn semantics_stage_runs_tinyvit_on_both_engines() {
    use deltavla_pipeline::SemanticsStage;
    let dir = common::fresh_dir("semantics-tinyvit");
    common::add_tiny_sam_weights(&dir, "tinyvit");
    let (channels, grid) = common::tiny_sam_features("tinyvit");
    let pool = common::pools_dividing(grid).0;
    let params = deltavla_pipeline::SemanticsParams {
        pool,
        ..Default::default()
    };
    let stage = SemanticsStage::from_weights_dir(
        &dir,
        burn::tensor::Device::flex(),
        "burn-flex (CPU)",
        params,
    )
    .expect("load")
    .expect("weights found");
    assert!(stage.random_test_weights());
    let frames = deltavla_kernels::testing::synthetic_frames(2, 96, 128, 5);
    let batch = FrameBatch::new("semantics test", 2, 96, 128, &frames).unwrap();
    let cpu = stage.features_of(Engine::CpuReference, &batch).unwrap();
    let gpu = stage
        .features_of(Engine::Wgpu(shared_gpu()), &batch)
        .unwrap();
    assert_eq!(cpu.len(), 2 * channels * (grid / pool) * (grid / pool));
    assert_close(
        "tinyvit features, wgpu vs cpu preprocessing",
        &gpu,
        &cpu,
        deltavla_kernels::testing::Tolerance {
            max_abs: 1e-4,
            max_rel: 1e-4,
        },
    );
    assert_ne!(
        cpu[..64],
        cpu[64..],
        "two different frames gave the same features"
    );
    assert!(cpu.iter().all(|v| v.is_finite()));
    let _ = std::fs::remove_dir_all(&dir);
}
