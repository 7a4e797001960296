//! LIBERO as LeRobot v2/v3 (written by pyarrow) and as the original HDF5 files (h5py).

use super::*;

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
        // Every action, state, timestamp and main-camera pixel as the writer wrote it.
        let python = python_with(&["pyarrow", "h5py", "PIL"]).unwrap();
        let compared = Command::new(python)
            .arg(scripts().join("compare_with_source.py"))
            .arg(&out)
            .arg(data.join("good").join(name))
            .arg(name)
            .output()
            .unwrap();
        assert!(
            compared.status.success(),
            "{name}: shards differ from the source:\n{}{}",
            text(&compared.stdout),
            text(&compared.stderr)
        );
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
            "ee_states has 2 rows",
        ),
        (
            "truncated_hdf5",
            "task_demo.hdf5",
            "not a readable HDF5 file",
        ),
        (
            "inf_state",
            "(episode task_demo.hdf5#demo_1)",
            "state of frame 3 contains inf",
        ),
        (
            "inf_actions",
            "(episode data/chunk-000/episode_000001.parquet)",
            "actions of frame 4 contains -inf",
        ),
        (
            "missing_codebase_version",
            "info.json",
            "'codebase_version'",
        ),
        ("missing_data_path", "info.json", "'data_path'"),
        ("missing_features", "info.json", "'features'"),
        (
            "v3_row_count",
            "(episode data/chunk-000/file-000.parquet#episode_1)",
            "meta/episodes says 7 frames, the data file has 5",
        ),
        (
            "v3_truncated",
            "file-000.parquet",
            "not a readable Parquet file",
        ),
    ];
    // Each bad run goes to a directory holding a good run's output, which must come through untouched.
    let good = dir.join("good");
    let made = prep_on(&data.join("good/lerobot_v2"), &good, &["--engine", "cpu"]);
    assert!(made.status.success(), "{}", text(&made.stderr));
    let good_outputs = outputs(&good);
    for (case, names, says) in cases {
        let out = dir.join(case);
        copy_dir(&good, &out);
        let result = prep_on(&data.join("bad").join(case), &out, &["--engine", "cpu"]);
        let stderr = text(&result.stderr);
        assert!(!result.status.success(), "{case} must fail");
        assert!(
            stderr.contains(names) && stderr.contains(says),
            "{case}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{case}: {stderr}");
        assert!(
            outputs(&out) == good_outputs,
            "{case}: the earlier run's output changed"
        );
    }
}

#[test]
fn on_error_skip_quarantines_bad_episodes_and_records_them() {
    let Some(data) = datasets() else { return };
    let dir = fresh_dir("foreign-skip");
    for (case, good, bad_key) in [
        ("nan_actions", 2, "task_demo.hdf5#demo_1"),
        ("inf_state", 1, "task_demo.hdf5#demo_1"),
        ("inf_actions", 1, "data/chunk-000/episode_000001.parquet"),
        (
            "v3_row_count",
            1,
            "data/chunk-000/file-000.parquet#episode_1",
        ),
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

#[test]
fn a_data_file_that_makes_the_parquet_crate_panic_is_a_clean_error() {
    let Some(data) = datasets() else { return };
    // An input the parquet fuzz target found: the parquet crate panics on it ("Decoder for dict should
    // have been set"). As an episode's data file it must be that episode's error, quarantinable.
    let crash = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/regressions/parquet/decoder-for-dict-panic");
    let dir = fresh_dir("foreign-parquet-panic");
    let source = dir.join("source");
    copy_dir(&data.join("good/lerobot_v2"), &source);
    std::fs::copy(&crash, source.join("data/chunk-000/episode_000001.parquet")).unwrap();
    let card = fails_then_quarantines(&source, &dir.join("out"), "parquet panic", |e| {
        e.contains("episode_000001.parquet") && e.contains("corrupt Parquet data")
    });
    assert_eq!(card["episodes"], 1);
    assert_eq!(
        card["quarantined"][0]["key"],
        "data/chunk-000/episode_000001.parquet"
    );
}
