//! `prep run --source` on data written by other tools, good and bad: LIBERO as LeRobot v2/v3 (pyarrow) and
//! HDF5 (h5py), LeRobot video (PyAV), RLDS (tfrecord), MCAP (the mcap writers). Shared helpers here, one
//! module per format. Needs python3 with the packages .ci/run installs.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

#[path = "../common/mod.rs"]
mod common;
mod libero;
mod mcap;
mod rlds;
mod roles;
mod video;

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

/// Copies the directory tree `from` to `to` (a fresh copy of an earlier run's output).
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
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
    let shard = common::first_shard(out);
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
