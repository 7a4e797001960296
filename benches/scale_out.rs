//! Scale-out on one machine: a generated dataset (the embedded sample scaled up) planned once, then computed
//! by 1, 2 and 4 local worker processes of the same plan (each its own output directory) and merged.
//! Reports each run's wall time and its ratio to 1 worker, and the cost of `prep plan` and `prep merge`
//! relative to the 1-worker run. On a machine with fewer cores than workers the ratios are CPU-bound.
//!
//! `cargo bench --workspace --bench scale_out [-- --episodes N --frames F --jobs J]`
//! (defaults: 64 episodes of 16 frames at 128², motion at 64², 1 thread per worker, 4 episodes per shard).

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use deltavla_pipeline::{write_embedded_sample, SampleSpec};

#[path = "support/flags.rs"]
mod flags;
use flags::flag;

fn prep() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_prep"));
    command.stdout(Stdio::null()).stderr(Stdio::inherit());
    command
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

fn main() {
    let (episodes, frames, jobs) = (
        flag("--episodes", 64),
        flag("--frames", 16),
        flag("--jobs", 1),
    );
    let root = std::env::temp_dir().join(format!("deltavla-scale-out-{}", std::process::id()));
    let spec = SampleSpec {
        lerobot_episodes: episodes,
        hdf5_episodes: 0,
        frames,
        ..SampleSpec::default()
    };
    let (lerobot, _) = write_embedded_sample(&root.join("dataset"), &spec).unwrap();
    println!("dataset: {episodes} episodes of {frames} frames; {jobs} thread(s) per worker");
    let planned = root.join("planned");
    let started = Instant::now();
    let status = prep()
        .args(["plan", "--dataset", "bench", "--quiet", "--engine", "cpu"])
        .args([
            "--motion-resolution",
            "64",
            "--episodes-per-shard",
            "4",
            "--jobs",
        ])
        .arg(jobs.to_string())
        .arg("--source")
        .arg(&lerobot)
        .arg("--out")
        .arg(&planned)
        .status()
        .unwrap();
    assert!(status.success());
    let plan_seconds = started.elapsed().as_secs_f64();
    let mut one_worker = None;
    for workers in [1usize, 2, 4] {
        let out = root.join(format!("workers-{workers}"));
        copy_dir(&planned, &out);
        let plan = out.join("plan.json");
        let started = Instant::now();
        let children: Vec<_> = (0..workers)
            .map(|i| {
                prep()
                    .args(["run", "--quiet", "--plan"])
                    .arg(&plan)
                    .args([
                        "--worker",
                        &format!("{i}/{workers}"),
                        "--jobs",
                        &jobs.to_string(),
                    ])
                    .spawn()
                    .unwrap()
            })
            .collect();
        for mut child in children {
            assert!(child.wait().unwrap().success());
        }
        let run_seconds = started.elapsed().as_secs_f64();
        let started = Instant::now();
        assert!(prep()
            .args(["merge", "--quiet", "--plan"])
            .arg(&plan)
            .status()
            .unwrap()
            .success());
        let merge_seconds = started.elapsed().as_secs_f64();
        let base = *one_worker.get_or_insert(run_seconds);
        println!(
            "{workers} worker(s): {run_seconds:.2} s ({:.2}x the 1-worker throughput), merge {merge_seconds:.3} s ({:.1} % of the 1-worker run)",
            base / run_seconds,
            100.0 * merge_seconds / base
        );
    }
    let base = one_worker.unwrap_or(f64::NAN);
    println!(
        "plan: {plan_seconds:.2} s ({:.1} % of the 1-worker run; it reads and hashes every episode once)",
        100.0 * plan_seconds / base
    );
    let _ = std::fs::remove_dir_all(&root);
}
