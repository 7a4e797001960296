//! Soak: `prep run` on a generated 1,000-episode dataset, killed with SIGKILL at random moments until a
//! run finishes; its output must be byte-identical to an uninterrupted run's, and peak memory and disk
//! must stay bounded. Reports the number of kills, each attempt's peak RSS, the wall time of the
//! interrupted and uninterrupted runs, and the output's size on disk.
//!
//! `cargo bench --workspace --bench soak [-- --episodes N --frames F --seed S]`
//! (the defaults: 1,000 episodes of 8 frames at 128², motion at 64² to keep a full run near a minute).

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use deltavla_pipeline::{write_embedded_sample, SampleSpec};

#[path = "support/flags.rs"]
mod flags;
use flags::flag;

/// Every output file (shards, manifest, card without its throughput section), by relative path.
fn outputs(out: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut stack = vec![out.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = entry.path();
            let rel = path.strip_prefix(out).unwrap().display().to_string();
            if rel.starts_with(".cache") {
                continue;
            }
            if path.is_dir() {
                stack.push(path);
            } else if rel == "data-card.json" {
                let mut card: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
                card.as_object_mut().unwrap().remove("throughput");
                files.insert(rel, card.to_string().into_bytes());
            } else if rel != "data-card.md" {
                files.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    files
}

fn disk_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let meta = entry.metadata().unwrap();
            if meta.is_dir() {
                stack.push(entry.path());
            } else {
                total += meta.len();
            }
        }
    }
    total
}

/// The peak resident set (`VmHWM`, KiB) of a running process, if it can be read.
fn peak_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn prep(source: &Path, out: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_prep"));
    command
        .args(["run", "--dataset", "soak", "--quiet", "--engine", "cpu"])
        .args(["--motion-resolution", "64", "--episodes-per-shard", "50"])
        .arg("--source")
        .arg(source)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    command
}

fn main() {
    let (episodes, frames, mut seed) = (
        flag("--episodes", 1000),
        flag("--frames", 8),
        flag("--seed", 7) as u64,
    );
    let root: PathBuf = std::env::temp_dir().join(format!("deltavla-soak-{}", std::process::id()));
    let spec = SampleSpec {
        lerobot_episodes: episodes,
        hdf5_episodes: 0,
        frames,
        ..SampleSpec::default()
    };
    let (lerobot, _) = write_embedded_sample(&root.join("dataset"), &spec).unwrap();
    println!("dataset: {episodes} episodes of {frames} frames (LeRobot v2, written by the embedded sample)");

    let reference = root.join("reference");
    let started = Instant::now();
    assert!(prep(&lerobot, &reference).status().unwrap().success());
    let uninterrupted = started.elapsed().as_secs_f64();
    println!(
        "uninterrupted run: {uninterrupted:.1} s, {:.1} MiB on disk",
        disk_bytes(&reference) as f64 / 1048576.0
    );

    let out = root.join("killed");
    let (mut kills, mut peaks) = (0usize, Vec::new());
    let started = Instant::now();
    loop {
        // A kill moment between 10 % and 60 % of an uninterrupted run (xorshift, seeded).
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let fraction = 0.1 + (seed % 1000) as f64 / 2000.0;
        let deadline = Duration::from_secs_f64(uninterrupted * fraction);
        let mut child = prep(&lerobot, &out).spawn().unwrap();
        let begun = Instant::now();
        let mut peak = 0;
        let finished = loop {
            if let Some(status) = child.try_wait().unwrap() {
                break Some(status);
            }
            peak = peak.max(peak_kib(child.id()).unwrap_or(0));
            if begun.elapsed() >= deadline {
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        peaks.push(peak);
        match finished {
            Some(status) => {
                assert!(status.success(), "the final run failed");
                break;
            }
            None => {
                child.kill().unwrap();
                let _ = child.wait();
                kills += 1;
            }
        }
        assert!(kills < 200, "no run finished after 200 kills");
    }
    let interrupted = started.elapsed().as_secs_f64();
    let same = outputs(&reference) == outputs(&out);
    let leftovers = outputs(&out).keys().filter(|k| k.ends_with(".tmp")).count();
    println!(
        "killed {kills} times, then finished: {interrupted:.1} s in all ({:.2}× the uninterrupted run)",
        interrupted / uninterrupted
    );
    let max_peak = peaks.iter().max().copied().unwrap_or(0);
    println!(
        "peak RSS per attempt: max {:.1} MiB, min {:.1} MiB",
        max_peak as f64 / 1024.0,
        peaks.iter().min().copied().unwrap_or(0) as f64 / 1024.0
    );
    println!(
        "disk: {:.1} MiB (uninterrupted {:.1} MiB), {leftovers} temporary files left",
        disk_bytes(&out) as f64 / 1048576.0,
        disk_bytes(&reference) as f64 / 1048576.0
    );
    println!("output bytes equal to the uninterrupted run: {same}");
    assert!(same, "the interrupted run's output differs");
    assert_eq!(leftovers, 0);
    let _ = std::fs::remove_dir_all(&root);
}
