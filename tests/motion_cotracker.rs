//! `prep run` with CoTracker3 as the motion tracker, on the embedded sample with the fixtures' reduced
//! CoTracker3 (random test weights): the motion columns name CoTracker3, its weights' SHA-256 and the
//! random-test-weights marking in the shard metadata and the card; outputs do not depend on --jobs; a rerun
//! is a no-op; `--tracker lk` keeps the weight-free tracker; `--tracker cotracker3` without weights is an
//! error that says what is missing.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::Path;

use serde_json::Value;

fn prep_run(weights: Option<&Path>, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "run",
        "--dataset",
        "libero",
        "--engine",
        "cpu",
        "--quiet",
        // 14 × 14 query points instead of 28 × 28 keep the CPU run short; the recipe is otherwise the same.
        "--motion-grid-step",
        "16",
        "--out",
        out.to_str().unwrap(),
    ];
    if let Some(weights) = weights {
        args.extend(["--weights", weights.to_str().unwrap()]);
    }
    args.extend_from_slice(extra);
    common::run_prep(&args)
}

#[test]
fn cotracker_motion_columns_carry_their_provenance_and_are_reproducible() {
    let root = common::fresh_dir("cotracker-motion");
    let weights = root.join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    let sha256 = common::add_tiny_cotracker_weights(&weights);

    let (a, b) = (root.join("a"), root.join("b"));
    let first = prep_run(Some(&weights), &a, &["--jobs", "1"]);
    assert!(first.status.success(), "{}", common::text(&first.stderr));
    let stderr = common::text(&first.stderr);
    assert!(
        stderr.contains("RANDOM TEST WEIGHTS"),
        "no warning:\n{stderr}"
    );
    let second = prep_run(Some(&weights), &b, &["--jobs", "3"]);
    assert!(second.status.success(), "{}", common::text(&second.stderr));
    assert_eq!(
        common::outputs(&a),
        common::outputs(&b),
        "outputs depend on --jobs"
    );
    let again = prep_run(Some(&weights), &a, &["--jobs", "2"]);
    assert!(common::text(&again.stdout).contains("up to date"));

    let card = common::read_card(&a);
    let motion = common::stage_record(&card, "motion");
    assert!(
        motion["params"]["tracker"]
            .as_str()
            .unwrap()
            .contains("CoTracker3"),
        "{motion}"
    );
    assert_eq!(
        motion["params"]["tracker_params"]["random_test_weights"],
        true
    );
    for column in ["motion.mask", "motion.displacement", "motion.visible"] {
        let provenance = &card["columns"][column]["provenance"];
        assert_eq!(provenance["weights_sha256"], sha256.as_str(), "{column}");
        assert_eq!(
            provenance["licence"], "random test weights, not a label",
            "{column}"
        );
        assert!(
            card["columns"][column]["meaning"]
                .as_str()
                .unwrap()
                .starts_with("RANDOM TEST WEIGHTS"),
            "{column}"
        );
    }
    assert!(card["statistics"]["motion.mask_vs_true_motion"]["iou"].is_number());

    // The weight-free tracker on request, with the same weights directory.
    let lk = root.join("lk");
    let output = prep_run(Some(&weights), &lk, &["--tracker", "lk"]);
    assert!(output.status.success(), "{}", common::text(&output.stderr));
    let lk_card = common::read_card(&lk);
    let provenance = &lk_card["columns"]["motion.mask"]["provenance"];
    assert!(provenance["producer"]
        .as_str()
        .unwrap()
        .contains("Lucas-Kanade"));
    assert_eq!(provenance["weights_sha256"], Value::Null);

    // CoTracker3 asked for without its weights: an error naming what is missing, nothing written.
    let none = root.join("none");
    let output = prep_run(None, &none, &["--tracker", "cotracker3"]);
    assert!(!output.status.success());
    let stderr = common::text(&output.stderr);
    assert!(
        stderr.contains("--tracker cotracker3 needs CoTracker3 weights"),
        "{stderr}"
    );
    assert!(!none.join("shards.json").exists());
    let _ = std::fs::remove_dir_all(&root);
}

/// `prep infer track` draws the tracks of a grid over the first frame of a clip; frames of another size are
/// refused naming the file.
/// CoTracker3 with its model on Burn's wgpu device resizes each group's frames there (the resample as a
/// Burn op, no host round trip); on Flex the engine resizes them. Both give the same tracks within a
/// stated tolerance: 1e-3 px + 1e-3 relative on the displacements (the preprocessing is the same f32
/// arithmetic on both; the network's sums run in another order on each backend), and visibility may flip
/// only for a few points (at most 5 %), where the score is at the 0.9 threshold.
#[test]
fn cotracker_tracks_agree_between_flex_and_the_resident_wgpu_path() {
    use deltavla_kernels::preprocess::{CotrackerPreprocess, ValueRange};
    use deltavla_kernels::{Engine, FrameBatch};
    use deltavla_pipeline::{CotrackerTracker, PointTracker};

    let root = common::fresh_dir("cotracker-resident");
    let weights = root.join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    common::add_tiny_cotracker_weights(&weights);
    let (frames, h, w) = (4, 48, 40);
    let pixels = deltavla_kernels::testing::synthetic_frames(frames, h, w, 9);
    let batch = FrameBatch::new("test", frames, h, w, &pixels).unwrap();
    let resize = CotrackerPreprocess {
        height: 32,
        width: 32,
        range: ValueRange::Raw255,
    };
    let pairs = [(0, 2), (1, 3)];
    let queries: Vec<[f32; 2]> = (0..3)
        .flat_map(|gy| (0..3).map(move |gx| [(gx * 10 + 6) as f32, (gy * 10 + 6) as f32]))
        .collect();
    let track = |device: burn::tensor::Device, name: &str| {
        let tracker = CotrackerTracker::from_weights_dir(&weights, device, name)
            .unwrap()
            .expect("the tiny CoTracker3 weights");
        let engine = Engine::Wgpu(deltavla_kernels::testing::shared_gpu());
        let params = tracker.params();
        let tracks = tracker
            .track(engine, &resize, &batch, &pairs, &queries)
            .unwrap();
        (params, tracks)
    };
    let (flex_params, (flex, flex_visible)) = track(burn::tensor::Device::flex(), "burn-flex");
    let (wgpu_params, (wgpu, wgpu_visible)) = track(
        burn::tensor::Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
        "burn-wgpu",
    );
    assert_eq!(flex_params["preprocessing_on"], "the engine");
    assert_eq!(
        wgpu_params["preprocessing_on"],
        "the model's device (Burn op)"
    );
    assert_eq!(flex.len(), pairs.len() * queries.len());
    assert_eq!(wgpu.len(), flex.len());
    let mut worst = 0f32;
    for (i, (a, b)) in flex.iter().zip(&wgpu).enumerate() {
        for axis in 0..2 {
            let diff = (a[axis] - b[axis]).abs();
            worst = worst.max(diff);
            assert!(
                diff <= 1e-3 + 1e-3 * a[axis].abs(),
                "track {i}: Flex {a:?}, wgpu {b:?}"
            );
        }
    }
    let flipped = flex_visible
        .iter()
        .zip(&wgpu_visible)
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        flipped * 20 <= flex_visible.len(),
        "{flipped} visibility flags differ"
    );
    println!("CoTracker3 Flex vs resident wgpu: max |Δ| {worst:.3e} px, {flipped} visibility flags differ");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn prep_infer_track_draws_tracks_and_rejects_mismatched_frames() {
    use deltavla_kernels::testing::fixtures::{Consumer, Manifest};
    const CLIP: Consumer = Consumer {
        fixture: "cotracker3_offline_tiny",
        files: &["io"],
        tensors: &["predictor_video_u8"],
    };
    let root = common::fresh_dir("infer-track");
    let weights = root.join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    common::add_tiny_cotracker_weights(&weights);
    let video = Manifest::load()
        .fixture(&CLIP)
        .tensors("io")
        .u8("predictor_video_u8");
    let [_, t, c, h, w]: [usize; 5] = video.shape.clone().try_into().unwrap();
    let mut frames = Vec::new();
    for f in 0..t {
        // CHW → HWC.
        let mut hwc = vec![0u8; h * w * c];
        for ch in 0..c {
            for i in 0..h * w {
                hwc[i * c + ch] = video.data[(f * c + ch) * h * w + i];
            }
        }
        let path = root.join(format!("frame_{f}.png"));
        image::save_buffer(
            &path,
            &hwc,
            w as u32,
            h as u32,
            image::ExtendedColorType::Rgb8,
        )
        .unwrap();
        frames.push(path);
    }
    let out = root.join("tracks.png");
    let step = 10;
    let mut args = vec![
        "infer".to_string(),
        "track".into(),
        "--weights".into(),
        weights.display().to_string(),
        "--grid-step".into(),
        step.to_string(),
        "--out".into(),
        out.display().to_string(),
        "--frames".into(),
    ];
    args.extend(frames.iter().map(|f| f.display().to_string()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let output = common::run_prep(&refs);
    assert!(output.status.success(), "{}", common::text(&output.stderr));
    let stdout = common::text(&output.stdout);
    let points = (h / step) * (w / step);
    assert!(
        stdout.contains(&format!("{points} points over {t} frames")),
        "{stdout}"
    );
    let drawn = image::open(&out).unwrap().to_rgb8();
    assert_eq!((drawn.width() as usize, drawn.height() as usize), (w, h));
    let first = image::open(&frames[0]).unwrap().to_rgb8();
    let changed = drawn
        .pixels()
        .zip(first.pixels())
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        changed >= points,
        "only {changed} pixels drawn for {points} tracks"
    );

    // A frame of another size.
    let odd = root.join("odd.png");
    image::save_buffer(
        &odd,
        &vec![0u8; 12 * 10 * 3],
        12,
        10,
        image::ExtendedColorType::Rgb8,
    )
    .unwrap();
    let output = common::run_prep(&[
        "infer",
        "track",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        root.join("x.png").to_str().unwrap(),
        "--frames",
        frames[0].to_str().unwrap(),
        odd.to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    assert!(common::text(&output.stderr).contains("odd.png"));
    assert!(!root.join("x.png").exists());
    let _ = std::fs::remove_dir_all(&root);
}

/// `--motion-cameras` must keep the main camera: the trainer reads its labels.
#[test]
fn motion_cameras_without_main_is_refused() {
    let root = common::fresh_dir("motion-cameras");
    let output = prep_run(None, &root.join("out"), &["--motion-cameras", "wrist"]);
    assert!(!output.status.success());
    let stderr = common::text(&output.stderr);
    assert!(
        stderr.contains("--motion-cameras must include main"),
        "{stderr}"
    );
    assert!(!root.join("out").join("shards.json").exists());
    let _ = std::fs::remove_dir_all(&root);
}
