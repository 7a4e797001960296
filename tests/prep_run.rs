//! `prep run` end to end on the embedded sample: determinism across --jobs, no-op reruns, resume after
//! SIGKILL at many moments, verify, and the committed reproducibility card.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::Path;
use std::time::Duration;

use common::{assert_same_outputs, fresh_dir, outputs, prep, run_prep, text};

fn run_ok(out: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let result = run_prep(&args);
    assert!(
        result.status.success(),
        "prep failed:\n{}{}",
        text(&result.stdout),
        text(&result.stderr)
    );
    text(&result.stdout)
}

#[test]
fn embedded_sample_outputs_do_not_depend_on_jobs_and_rerun_is_a_noop() {
    let dir = fresh_dir("jobs");
    let (one, three) = (dir.join("one"), dir.join("three"));
    run_ok(&one, &["--jobs", "1"]);
    run_ok(&three, &["--jobs", "3"]);
    assert_same_outputs(&one, &three);

    let before = outputs(&one);
    let again = run_ok(&one, &["--jobs", "2"]);
    assert!(again.contains("up to date"), "{again}");
    assert_eq!(outputs(&one), before);

    let verify = run_prep(&["verify", one.to_str().unwrap()]);
    assert!(verify.status.success(), "{}", text(&verify.stdout));
    let card: serde_json::Value = serde_json::from_slice(&before["data-card.json"]).unwrap();
    assert_eq!(card["synthetic"], true);
    assert_eq!(card["episodes"], 4);
    assert!(card["warning"].as_str().unwrap().contains("SYNTHETIC"));
    let iou = card["statistics"]["motion.mask_vs_true_motion"]["iou"]
        .as_f64()
        .unwrap();
    assert!(
        iou > 0.1,
        "the motion mask should overlap the true motion (IoU {iou})"
    );
    let coverage = card["statistics"]["motion.mask"]["coverage"]
        .as_f64()
        .unwrap();
    assert!(coverage > 0.01 && coverage < 0.5, "coverage {coverage}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_changed_parameter_recomputes_and_a_tampered_shard_is_reported() {
    let dir = fresh_dir("params");
    let out = dir.join("out");
    run_ok(&out, &[]);
    let changed = run_ok(&out, &["--motion-threshold", "2.0"]);
    assert!(changed.contains("4 stage runs computed"), "{changed}");
    let shard = common::first_shard(&out);
    let mut bytes = std::fs::read(&shard).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let verify = run_prep(&["verify", out.to_str().unwrap()]);
    assert!(!verify.status.success());
    assert!(
        text(&verify.stdout).contains("MISMATCH"),
        "{}",
        text(&verify.stdout)
    );
    // A rerun repairs it.
    run_ok(&out, &["--motion-threshold", "2.0"]);
    assert!(run_prep(&["verify", out.to_str().unwrap()])
        .status
        .success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every shard present after a kill is complete: it parses to its last row group.
fn assert_no_partial_shards(out: &Path) {
    let Ok(entries) = std::fs::read_dir(out.join("shards")) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.ends_with(".parquet") {
            assert!(
                name.starts_with('.') && name.ends_with(".tmp"),
                "unexpected file {name}"
            );
            continue;
        }
        let file = std::fs::File::open(entry.path()).unwrap();
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap_or_else(|e| {
                panic!("{name} looks complete but is not a valid Parquet file: {e}")
            })
            .build()
            .unwrap();
        for batch in reader {
            batch.unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
}

/// Files directly in `dir` whose names end with `suffix` (0 when it does not exist).
fn count_files(dir: &Path, suffix: &str) -> usize {
    std::fs::read_dir(dir).map_or(0, |entries| {
        entries
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().ends_with(suffix))
            .count()
    })
}

/// The numbers `prep run` reports: (shards written, shards unchanged, stage runs computed, cached).
fn reported_counts(stdout: &str) -> (usize, usize, usize, usize) {
    let number_before = |what: &str| -> usize {
        let end = stdout
            .find(what)
            .unwrap_or_else(|| panic!("no '{what}' in: {stdout}"));
        stdout[..end]
            .trim_end()
            .rsplit(|c: char| !c.is_ascii_digit())
            .next()
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no count before '{what}' in: {stdout}"))
    };
    (
        number_before(" shards written"),
        number_before(" unchanged"),
        number_before(" stage runs computed"),
        number_before(" cached"),
    )
}

#[test]
fn killed_runs_resume_to_the_same_bytes() {
    // One episode at a time, small shards: the run's progress is visible on disk, episode by episode (a
    // cache entry when its labels are computed, a shard when its episodes are done).
    let settings = [
        "--engine",
        "cpu",
        "--jobs",
        "1",
        "--episodes-per-shard",
        "1",
    ];
    let dir = fresh_dir("kill");
    let reference = dir.join("reference");
    run_ok(&reference, &settings);
    let cache = |out: &Path| count_files(&out.join(".cache/motion"), ".safetensors");
    let shards = |out: &Path| count_files(&out.join("shards"), ".parquet");
    let total_shards = shards(&reference);
    // Where to kill: once this many episodes' labels are cached (0: the sample is written), plus a delay
    // that lands inside the next episode's work or its shard's write.
    let points: [(usize, u64); 10] = [
        (0, 0),
        (1, 0),
        (1, 150),
        (1, 300),
        (2, 0),
        (2, 300),
        (3, 0),
        (3, 150),
        (3, 300),
        (3, 450),
    ];
    for (k, (cached, delay_ms)) in points.into_iter().enumerate() {
        let point = format!("{cached} episodes cached + {delay_ms} ms");
        let out = dir.join(format!("killed-{k}"));
        let mut child = prep()
            .args([
                "run",
                "--dataset",
                "libero",
                "--quiet",
                "--out",
                out.to_str().unwrap(),
            ])
            .args(settings)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let started = std::time::Instant::now();
        while !(out.join("embedded-sample/SAMPLE_COMPLETE").is_file() && cache(&out) >= cached) {
            assert!(
                child.try_wait().unwrap().is_none(),
                "{point}: the run ended before the kill point"
            );
            assert!(
                started.elapsed() < Duration::from_secs(120),
                "{point}: never reached"
            );
            std::thread::sleep(Duration::from_millis(2));
        }
        std::thread::sleep(Duration::from_millis(delay_ms));
        assert!(
            child.try_wait().unwrap().is_none(),
            "{point}: the run ended before it was killed"
        );
        child.kill().unwrap(); // SIGKILL
        let _ = child.wait();
        assert_no_partial_shards(&out);
        let (kept_cache, kept_shards) = (cache(&out), shards(&out));
        assert!(kept_cache >= cached, "{point}");
        // The rerun resumes: what was cached is not recomputed, finished shards are not rewritten.
        let (shards_written, unchanged, computed, from_cache) =
            reported_counts(&run_ok(&out, &settings));
        assert_eq!(
            from_cache, kept_cache,
            "{point}: every cached stage run is reused"
        );
        assert_eq!(computed + from_cache, 4, "{point}");
        // A shard finished before the kill but not yet in shards.json is written again, with the same bytes.
        assert!(
            unchanged <= kept_shards,
            "{point}: {unchanged} shards unchanged, {kept_shards} on disk"
        );
        assert_eq!(shards_written + unchanged, total_shards, "{point}");
        assert_same_outputs(&reference, &out);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// CI's reproducibility check: the embedded sample through the CPU engine (bit-identical on every machine)
/// must give exactly the shard and column hashes of the committed card. After an intended change, refresh it
/// with `prep run --dataset libero --engine cpu --out DIR && cp -r DIR/data-card.* DIR/thumbnails data-cards/embedded-sample-cpu/`.
#[test]
fn reproducibility_embedded_sample_matches_committed_card() {
    let dir = fresh_dir("repro");
    let out = dir.join("out");
    run_ok(&out, &["--engine", "cpu"]);
    let committed_path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("data-cards/embedded-sample-cpu/data-card.json");
    let committed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&committed_path).expect("committed card"))
            .unwrap();
    let fresh = common::read_card(&out);
    let mut changes = Vec::new();
    let (old, new) = (
        &committed["reproducibility"]["shards"],
        &fresh["reproducibility"]["shards"],
    );
    for (file, entry) in new.as_object().unwrap() {
        let Some(before) = old.get(file) else {
            changes.push(format!("new shard {file}"));
            continue;
        };
        if before["sha256"] != entry["sha256"] {
            let columns: Vec<String> = entry["column_sha256"]
                .as_object()
                .unwrap()
                .iter()
                .filter(|(column, hash)| before["column_sha256"].get(column.as_str()) != Some(hash))
                .map(|(column, _)| column.clone())
                .collect();
            changes.push(format!("{file}: changed columns {columns:?}"));
        }
    }
    for file in old.as_object().unwrap().keys() {
        if new.get(file).is_none() {
            changes.push(format!("shard {file} is gone"));
        }
    }
    if committed["source"]["content_sha256"] != fresh["source"]["content_sha256"] {
        changes.push("the embedded sample's content changed".into());
    }
    assert!(
        changes.is_empty(),
        "output differs from {}:\n{}",
        committed_path.display(),
        changes.join("\n")
    );
    let without = |mut card: serde_json::Value| {
        card.as_object_mut()
            .and_then(|o| o.remove(deltavla_pipeline::THROUGHPUT_KEY));
        card
    };
    assert_eq!(
        without(committed),
        without(fresh),
        "card fields other than the hashes (and this run's throughput) changed"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
