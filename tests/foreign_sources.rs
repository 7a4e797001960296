//! `prep run --source` on LIBERO data written by other tools (pyarrow, h5py): LeRobot v2 and v3 and the
//! original HDF5 layout, good and bad. The shards are then opened with pyarrow against the documented schema.
//! Needs python3 with pyarrow, h5py and numpy (.ci/run installs them).

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::{fresh_dir, outputs, python_with, run_prep, text};

fn scripts() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python")
}

/// Runs `tests/python/SCRIPT DIR` (python3 with `modules`) into a fresh directory `name`; the directory.
fn generate(script: &str, modules: &[&str], name: &str) -> Option<PathBuf> {
    let python = python_with(modules)?;
    let dir = fresh_dir(name);
    let made = Command::new(python)
        .arg(scripts().join(script))
        .arg(&dir)
        .output()
        .expect("python runs");
    assert!(
        made.status.success(),
        "{script} failed: {}",
        text(&made.stderr)
    );
    Some(dir)
}

/// The datasets, written once per test process.
fn datasets() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        generate(
            "make_foreign_libero.py",
            &["pyarrow", "h5py", "numpy"],
            "foreign-data",
        )
    })
    .as_deref()
}

fn prep_on(source: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--source",
        source.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_prep(&args)
}

/// `prep run` on a bad source fails without a panic and its stderr passes `says`; with `--on-error skip`
/// (one episode per shard) it succeeds. The card of the skipping run.
fn fails_then_quarantines(
    source: &Path,
    out: &Path,
    case: &str,
    says: impl Fn(&str) -> bool,
) -> serde_json::Value {
    let result = prep_on(source, &out.join("fail"), &[]);
    let stderr = text(&result.stderr);
    assert!(!result.status.success(), "{case} must fail");
    assert!(says(&stderr), "{case}: {stderr}");
    assert!(!stderr.contains("panicked"), "{case}: {stderr}");
    let skip = out.join("skip");
    let skipped = prep_on(
        source,
        &skip,
        &["--on-error", "skip", "--episodes-per-shard", "1"],
    );
    assert!(
        skipped.status.success(),
        "{case}: {}",
        text(&skipped.stderr)
    );
    common::read_card(&skip)
}

/// Runs tests/python/check_shards.py on an output directory.
fn check_with_pyarrow(python: &str, out: &Path) -> String {
    let check = Command::new(python)
        .arg(scripts().join("check_shards.py"))
        .arg(out)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}: pyarrow check failed:\n{}{}",
        out.display(),
        text(&check.stdout),
        text(&check.stderr)
    );
    text(&check.stdout)
}

/// make_foreign_libero.py marks the stored top-left pixel of every HDF5 frame (blue = 200); LIBERO stores
/// frames upside-down, so in the shards that pixel must be the bottom-right one.
fn assert_hdf5_frames_are_upright(out: &Path) {
    let shard = std::fs::read_dir(out.join("shards"))
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .path();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(shard).unwrap(),
    )
    .unwrap()
    .build()
    .unwrap();
    let batch = reader.into_iter().next().unwrap().unwrap();
    let images = batch
        .column_by_name("observation.images.agentview")
        .unwrap();
    let images = images
        .as_any()
        .downcast_ref::<arrow_array::BinaryArray>()
        .unwrap();
    let frame = image::load_from_memory(images.value(0)).unwrap().to_rgb8();
    let (w, h) = frame.dimensions();
    assert_eq!(
        frame.get_pixel(w - 1, h - 1)[2],
        200,
        "the marked pixel must be bottom-right"
    );
    assert_eq!(frame.get_pixel(0, 0)[2], 0);
}

#[test]
fn good_foreign_datasets_become_valid_shards() {
    let Some(data) = datasets() else { return };
    let python = python_with(&["pyarrow"]).unwrap();
    let dir = fresh_dir("foreign-good");
    for (name, episodes, frames) in [
        ("lerobot_v2", 2, 12),
        ("lerobot_v3", 2, 10),
        ("hdf5", 11, 44),
    ] {
        let out = dir.join(name);
        let result = prep_on(&data.join("good").join(name), &out, &[]);
        assert!(result.status.success(), "{name}: {}", text(&result.stderr));
        let card = common::read_card(&out);
        assert_eq!(card["episodes"], episodes, "{name}");
        assert_eq!(card["frames"], frames, "{name}");
        assert_eq!(card["synthetic"], false);
        check_with_pyarrow(python, &out);
    }
    assert_hdf5_frames_are_upright(&dir.join("hdf5"));
    // demo_10 sorts after demo_9.
    let out = dir.join("hdf5");
    let check = Command::new(python)
        .arg("-c")
        .arg(format!(
            "import pyarrow.parquet as pq, glob, io\n\
             t = pq.read_table(sorted(glob.glob('{}/shards/*.parquet')))\n\
             keys = t.column('episode_key').to_pylist()\n\
             order = [k for i, k in enumerate(keys) if i == 0 or keys[i-1] != k]\n\
             print('|'.join(order))",
            out.display()
        ))
        .output()
        .unwrap();
    let order = text(&check.stdout);
    let demos: Vec<&str> = order
        .trim()
        .split('|')
        .map(|k| k.rsplit('#').next().unwrap())
        .collect();
    let expected: Vec<String> = (0..11).map(|d| format!("demo_{d}")).collect();
    assert_eq!(demos, expected, "{}", text(&check.stderr));
}

#[test]
fn bad_inputs_fail_clearly_naming_file_and_episode() {
    let Some(data) = datasets() else { return };
    let dir = fresh_dir("foreign-bad");
    let cases = [
        (
            "truncated_parquet",
            "episode_000001.parquet",
            "Corrupt footer",
        ),
        ("missing_fps", "info.json", "'fps'"),
        (
            "wrong_image_size",
            "episode_000000.parquet",
            "info.json declares 64×64",
        ),
        (
            "corrupt_png",
            "(episode data/chunk-000/episode_000000.parquet)",
            "frame 2: cannot decode image",
        ),
        (
            "nan_actions",
            "(episode task_demo.hdf5#demo_1)",
            "actions of frame 2 contains NaN",
        ),
        (
            "empty_instruction",
            "task_demo.hdf5",
            "empty language instruction",
        ),
        (
            "frame_count_mismatch",
            "(episode task_demo.hdf5#demo_0)",
            "ee_states 2",
        ),
        (
            "truncated_hdf5",
            "task_demo.hdf5",
            "not a readable HDF5 file",
        ),
    ];
    for (case, names, says) in cases {
        let result = prep_on(&data.join("bad").join(case), &dir.join(case), &[]);
        let stderr = text(&result.stderr);
        assert!(!result.status.success(), "{case} must fail");
        assert!(
            stderr.contains(names) && stderr.contains(says),
            "{case}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{case}: {stderr}");
    }
}

#[test]
fn on_error_skip_quarantines_bad_episodes_and_records_them() {
    let Some(data) = datasets() else { return };
    let dir = fresh_dir("foreign-skip");
    for (case, good, bad_key) in [
        ("nan_actions", 2, "task_demo.hdf5#demo_1"),
        (
            "truncated_parquet",
            1,
            "data/chunk-000/episode_000001.parquet",
        ),
    ] {
        let out = dir.join(case);
        let result = prep_on(
            &data.join("bad").join(case),
            &out,
            &["--on-error", "skip", "--episodes-per-shard", "1"],
        );
        assert!(result.status.success(), "{case}: {}", text(&result.stderr));
        let card = common::read_card(&out);
        assert_eq!(card["episodes"], good, "{case}");
        let quarantined = card["quarantined"].as_array().unwrap();
        assert_eq!(quarantined.len(), 1, "{case}");
        assert_eq!(quarantined[0]["key"], bad_key);
        let markdown = std::fs::read_to_string(out.join("data-card.md")).unwrap();
        assert!(
            markdown.contains(bad_key),
            "{case}: the card lists the quarantined episode"
        );
    }
}

#[test]
fn a_failing_run_loses_nothing_already_written() {
    let Some(data) = datasets() else { return };
    let dir = fresh_dir("foreign-keep");
    let source = dir.join("source");
    let copy = Command::new("cp")
        .arg("-r")
        .arg(data.join("good/lerobot_v2"))
        .arg(&source)
        .status()
        .unwrap();
    assert!(copy.success());
    let out = dir.join("out");
    assert!(prep_on(&source, &out, &["--episodes-per-shard", "1"])
        .status
        .success());
    let before = outputs(&out);
    // The source goes bad; the next run fails, and what the first run wrote is intact.
    let victim = source.join("data/chunk-000/episode_000001.parquet");
    std::fs::write(&victim, b"PAR1 not really").unwrap();
    let result = prep_on(&source, &out, &["--episodes-per-shard", "1"]);
    assert!(!result.status.success());
    assert_eq!(outputs(&out), before);
    assert!(run_prep(&["verify", out.to_str().unwrap()])
        .status
        .success());
}

#[test]
fn embedded_sample_shards_open_in_pyarrow_with_the_documented_schema() {
    let Some(python) = python_with(&["pyarrow"]) else {
        return;
    };
    let dir = fresh_dir("pyarrow-embedded");
    let out = dir.join("out");
    let result = run_prep(&[
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(result.status.success(), "{}", text(&result.stderr));
    let summary = check_with_pyarrow(python, &out);
    assert!(summary.starts_with("ok: 1 shards, 96 rows"), "{summary}");
}

/// LeRobot video datasets written by PyAV (AV1 and H.264, v2.1 and v3.0) and what PyAV decodes from them,
/// once per test process.
fn video_datasets() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        generate(
            "make_lerobot_video.py",
            &["av", "pyarrow", "numpy"],
            "foreign-video",
        )
    })
    .as_deref()
}

#[test]
fn lerobot_video_frames_are_the_frames_pyav_decodes() {
    use deltavla_pipeline::{open_source, MAIN_CAMERA, WRIST_CAMERA};
    let Some(data) = video_datasets() else { return };
    for (dataset, features) in [
        (
            "v21",
            vec![
                (MAIN_CAMERA, "observation.images.image"),
                (WRIST_CAMERA, "observation.images.wrist_image"),
            ],
        ),
        ("v30", vec![(MAIN_CAMERA, "observation.images.image")]),
    ] {
        let source = open_source(&data.join("good").join(dataset)).unwrap();
        let description = source.describe();
        assert!(
            description.contains("av1") && description.contains("OpenCV"),
            "{description}"
        );
        let refs = source.episodes().unwrap();
        assert!(refs.len() >= 2, "{dataset}");
        for (e, episode_ref) in refs.iter().enumerate() {
            let episode = source.load(episode_ref, e as u32).unwrap();
            // The writer's state is episode + step in every component: the rows are this episode's.
            let first_state: Vec<f32> = episode.state.iter().step_by(8).copied().collect();
            let written: Vec<f32> = (0..episode.frames).map(|k| (e + k) as f32).collect();
            assert_eq!(first_state, written, "{dataset} episode {e}: its own rows");
            for (camera, feature) in &features {
                let expected = std::fs::read(
                    data.join("reference")
                        .join(dataset)
                        .join(feature)
                        .join(format!("episode_{e}.rgb")),
                )
                .unwrap();
                let frames = episode
                    .cameras
                    .iter()
                    .find(|c| c.name == *camera)
                    .unwrap_or_else(|| panic!("{dataset}: no {camera} camera"));
                assert_eq!(
                    frames.pixels.len(),
                    episode.frames * frames.height * frames.width * 3,
                    "{dataset} episode {e} {feature}: one frame per row"
                );
                let differing = frames
                    .pixels
                    .iter()
                    .zip(&expected)
                    .filter(|(a, b)| a != b)
                    .count();
                assert!(
                    frames.pixels.len() == expected.len() && differing == 0,
                    "{dataset} episode {e} {feature}: {} bytes vs PyAV's {}, {differing} differ",
                    frames.pixels.len(),
                    expected.len()
                );
            }
        }
    }
    // Out of order, as parallel workers ask: the last episode first (a fresh decoder seeks 4.9 s in), then
    // the first, then the last again from the first's decoder (more than 4 s ahead: it seeks). The
    // frames are the same.
    let v30 = open_source(&data.join("good/v30")).unwrap();
    let refs = v30.episodes().unwrap();
    for e in [2usize, 0, 2, 1] {
        let episode = v30.load(&refs[e], e as u32).unwrap();
        let expected = std::fs::read(data.join(format!(
            "reference/v30/observation.images.image/episode_{e}.rgb"
        )))
        .unwrap();
        assert!(
            episode.camera(MAIN_CAMERA).unwrap().pixels == expected,
            "v30 episode {e}, read out of order"
        );
    }
    // Both layouts label end to end; the card names the format and the decoder.
    let dir = fresh_dir("foreign-video-prep");
    for dataset in ["v21", "v30"] {
        let out = dir.join(dataset);
        let result = prep_on(&data.join("good").join(dataset), &out, &[]);
        assert!(
            result.status.success(),
            "{dataset}: {}",
            text(&result.stderr)
        );
        let card = common::read_card(&out);
        let described = card["source"]["description"].as_str().unwrap();
        assert!(
            described.contains("LeRobot") && described.contains("video decoded by OpenCV"),
            "{described}"
        );
        assert_eq!(card["source"]["format"], "lerobot");
    }
    // The format can be named; naming the wrong one fails clearly, naming the path.
    let source = data.join("good/v21");
    let named = prep_on(&source, &dir.join("named"), &["--format", "lerobot"]);
    assert!(named.status.success(), "{}", text(&named.stderr));
    let wrong = prep_on(&source, &dir.join("wrong"), &["--format", "libero-hdf5"]);
    let stderr = text(&wrong.stderr);
    assert!(!wrong.status.success());
    assert!(stderr.contains(source.to_str().unwrap()), "{stderr}");
}

#[test]
fn bad_videos_fail_clearly_naming_file_and_episode() {
    let Some(data) = video_datasets() else { return };
    let dir = fresh_dir("foreign-video-bad");
    for (case, names, says) in [
        (
            "truncated_mp4",
            "observation.images.image/episode_000001.mp4",
            "cannot open the video (missing, truncated",
        ),
        (
            "truncated_frames",
            "observation.images.image/episode_000001.mp4",
            "before the frame of row",
        ),
        (
            "short_video",
            "episode_000001.mp4",
            "the video ends after its frame at 0.800000 s, before the frame of row 9",
        ),
        (
            "missing_video",
            "observation.images.wrist_image/episode_000000.mp4",
            "cannot open the video",
        ),
    ] {
        // --on-error skip: the bad episode is quarantined, the other one labelled.
        let card =
            fails_then_quarantines(&data.join("bad").join(case), &dir.join(case), case, |e| {
                e.contains(names) && e.contains(says) && e.contains("(episode ")
            });
        assert_eq!(card["episodes"], 1, "{case}");
        assert_eq!(card["quarantined"].as_array().unwrap().len(), 1, "{case}");
    }
}

/// An RLDS dataset written by the `tfrecord` package (JPEG frames by Pillow), once per test process.
fn rlds_datasets() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        generate(
            "make_rlds.py",
            &["tfrecord", "PIL", "numpy"],
            "foreign-rlds",
        )
    })
    .as_deref()
}

#[test]
fn rlds_episodes_are_what_the_writer_wrote() {
    use deltavla_pipeline::{open_source_as, MAIN_CAMERA, WRIST_CAMERA};
    let Some(data) = rlds_datasets() else { return };
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("expected.json")).unwrap())
            .unwrap();
    let (format, source) = open_source_as(&data.join("good/libero_rlds"), None).unwrap();
    assert_eq!(format, "rlds");
    let refs = source.episodes().unwrap();
    let expected = expected.as_array().unwrap();
    assert_eq!(
        refs.len(),
        expected.len(),
        "one episode per record, over both files"
    );
    for (e, (r, want)) in refs.iter().zip(expected).enumerate() {
        let episode = source.load(r, e as u32).unwrap();
        assert_eq!(
            episode.frames as u64,
            want["steps"].as_u64().unwrap(),
            "{}",
            r.key
        );
        assert_eq!(episode.instruction, want["instruction"].as_str().unwrap());
        let floats = |v: &serde_json::Value| -> Vec<f32> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect()
        };
        assert_eq!(episode.state, floats(&want["state"]), "{}", r.key);
        assert_eq!(episode.actions, floats(&want["action"]), "{}", r.key);
        assert_eq!((episode.state_dim, episode.action_dim), (8, 7));
        for (camera, name) in [(MAIN_CAMERA, "agentview"), (WRIST_CAMERA, "wrist")] {
            let reference =
                std::fs::read(data.join(format!("reference/png_{e}_{name}.rgb"))).unwrap();
            assert_eq!(
                episode.camera(camera).unwrap().pixels,
                reference,
                "{} {camera}",
                r.key
            );
        }
    }
    // JPEG frames (as TFDS stores LIBERO's): our decoder (the image crate's zune-jpeg) against
    // libjpeg-turbo's (Pillow's, as tf.io.decode_jpeg) decode of the same bytes. Two JPEG decoders may
    // round the inverse DCT and the chroma upsampling differently: within 4 levels.
    let jpeg = open_source_as(&data.join("good/libero_rlds_jpeg"), None)
        .unwrap()
        .1;
    let r = &jpeg.episodes().unwrap()[0];
    let episode = jpeg.load(r, 0).unwrap();
    for (camera, name) in [(MAIN_CAMERA, "agentview"), (WRIST_CAMERA, "wrist")] {
        let reference = std::fs::read(data.join(format!("reference/jpeg_{name}.rgb"))).unwrap();
        let ours = &episode.camera(camera).unwrap().pixels;
        assert_eq!(ours.len(), reference.len());
        let worst = ours
            .iter()
            .zip(&reference)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        eprintln!(
            "JPEG {camera}: largest difference from libjpeg-turbo's (Pillow's) decode {worst}"
        );
        assert!(
            worst <= 4,
            "{camera}: JPEG decode differs from libjpeg-turbo's by {worst}"
        );
    }
    // End to end: the card records the format.
    let out = fresh_dir("foreign-rlds-prep");
    let result = prep_on(&data.join("good/libero_rlds"), &out, &[]);
    assert!(result.status.success(), "{}", text(&result.stderr));
    assert_eq!(common::read_card(&out)["source"]["format"], "rlds");
    assert_eq!(common::read_card(&out)["episodes"], 3);
}

#[test]
fn bad_rlds_records_fail_naming_file_and_episode() {
    let Some(data) = rlds_datasets() else { return };
    let dir = fresh_dir("foreign-rlds-bad");
    for (case, says) in [
        ("crc_error", "record 1 (byte"),
        ("truncated", "the file ends inside the record (truncated)"),
        ("missing_action", "no steps/action feature"),
    ] {
        let named = "tfrecord-00000-of-00002 (episode libero_spatial_no_noops-train.tfrecord-00000-of-00002#1)";
        let card =
            fails_then_quarantines(&data.join("bad").join(case), &dir.join(case), case, |e| {
                e.contains(named) && e.contains(says)
            });
        assert_eq!(card["episodes"], 1, "{case}");
        assert_eq!(
            card["quarantined"][0]["key"],
            "libero_spatial_no_noops-train.tfrecord-00000-of-00002#1"
        );
    }
}

/// ROS 2 MCAP recordings written by the `mcap` / `mcap-ros2-support` writers, once per test process.
fn mcap_datasets() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| generate("make_mcap.py", &["mcap_ros2", "numpy"], "foreign-mcap"))
        .as_deref()
}

#[test]
fn mcap_recordings_are_aligned_episodes_of_what_was_recorded() {
    use deltavla_pipeline::{open_source_as, MAIN_CAMERA, WRIST_CAMERA};
    let Some(data) = mcap_datasets() else { return };
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("expected.json")).unwrap())
            .unwrap();
    let (format, source) = open_source_as(&data.join("good/robot"), None).unwrap();
    assert_eq!(format, "mcap-ros2");
    let refs = source.episodes().unwrap();
    assert_eq!(refs.len(), 2, "one episode per recording");
    let floats = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    for (n, (r, want)) in refs.iter().zip(expected.as_array().unwrap()).enumerate() {
        let episode = source.load(r, n as u32).unwrap();
        assert_eq!(
            episode.frames as u64,
            want["frames"].as_u64().unwrap(),
            "{}",
            r.key
        );
        assert_eq!(episode.instruction, want["instruction"].as_str().unwrap());
        assert_eq!(episode.fps, 10.0);
        // The 30 Hz state stream is sampled at the 10 fps frame times (nearest message).
        assert_eq!(episode.state, floats(&want["state"]), "{}: state", r.key);
        assert_eq!(
            episode.actions,
            floats(&want["action"]),
            "{}: actions",
            r.key
        );
        for (camera, name) in [(MAIN_CAMERA, "agentview"), (WRIST_CAMERA, "wrist")] {
            let reference = std::fs::read(data.join(format!("reference/{n}_{name}.rgb"))).unwrap();
            assert_eq!(
                episode.camera(camera).unwrap().pixels,
                reference,
                "{} {camera}: raw rgb8 and PNG frames as recorded",
                r.key
            );
        }
    }
    let out = fresh_dir("foreign-mcap-prep");
    let result = prep_on(&data.join("good/robot"), &out, &[]);
    assert!(result.status.success(), "{}", text(&result.stderr));
    let card = common::read_card(&out);
    assert_eq!(card["source"]["format"], "mcap-ros2");
    assert_eq!(card["episodes"], 2);
}

#[test]
fn bad_mcap_recordings_fail_naming_file_and_episode() {
    let Some(data) = mcap_datasets() else { return };
    let dir = fresh_dir("foreign-mcap-bad");
    // Damaged chunk bytes are caught by the MCAP reader (framing, decompression) or, where the writer
    // left the chunk CRC out, by the payload's own checks (here the PNG's CRC): either way a clear error.
    for (case, says) in [
        (
            "corrupt_chunk",
            &["corrupt MCAP data", "cannot decode image"][..],
        ),
        ("missing_topic", &["no messages on topic /action"][..]),
    ] {
        let card =
            fails_then_quarantines(&data.join("bad").join(case), &dir.join(case), case, |e| {
                e.contains("episode_001.mcap (episode episode_001.mcap)")
                    && says.iter().any(|s| e.contains(s))
            });
        assert_eq!(card["episodes"], 1, "{case}");
        assert_eq!(card["quarantined"][0]["key"], "episode_001.mcap");
    }
}
