//! Scale-out on one machine: `prep plan` seals the work, workers compute their slices in parallel
//! processes, `prep status` tells done from missing, `prep merge` writes the same bytes as the plan run in
//! one process, a finished slice rerun writes nothing, and an edited plan is refused.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::SystemTime;

use common::{assert_same_outputs, copy_dir, fresh_dir, prep, text};
use serde_json::Value;

fn prep_ok(args: &[&str]) -> Output {
    let out = prep().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "prep {args:?}: {}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    out
}

/// A plan of the embedded sample, one episode per shard, in `dir`.
fn plan_in(dir: &Path) -> PathBuf {
    prep_ok(&[
        "plan",
        "--dataset",
        "libero",
        "--engine",
        "cpu",
        "--episodes-per-shard",
        "1",
        "--quiet",
        "--out",
        dir.to_str().unwrap(),
    ]);
    dir.join("plan.json")
}

/// Modification times of every file under `dir`.
fn mtimes(dir: &Path, out: &mut BTreeMap<PathBuf, SystemTime>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            mtimes(&path, out);
        } else {
            out.insert(path.clone(), entry.metadata().unwrap().modified().unwrap());
        }
    }
}

#[test]
fn workers_merge_to_the_bytes_of_one_process() {
    let root = fresh_dir("scale-out");
    let single = root.join("single");
    let plan = plan_in(&single);
    let sealed: Value = serde_json::from_str(&std::fs::read_to_string(&plan).unwrap()).unwrap();
    let shards = sealed["plan"]["shards"].as_array().unwrap().len();
    assert!(
        shards >= 3,
        "the sample should give several shards, got {shards}"
    );
    // The same plan (and the embedded sample `prep plan` wrote beside it) in another directory, to be
    // computed by three workers at once.
    let split = root.join("split");
    copy_dir(&single, &split);
    let plan_b = split.join("plan.json");

    prep_ok(&["run", "--plan", plan.to_str().unwrap(), "--quiet"]);
    prep_ok(&["verify", single.to_str().unwrap()]);
    let plan_b_arg = plan_b.to_str().unwrap().to_string();
    let status = prep()
        .args(["status", "--plan", &plan_b_arg])
        .output()
        .unwrap();
    assert!(!status.status.success(), "nothing is done yet");
    assert!(
        text(&status.stdout).contains("missing"),
        "{}",
        text(&status.stdout)
    );
    let merged_early = prep()
        .args(["merge", "--plan", &plan_b_arg])
        .output()
        .unwrap();
    assert!(!merged_early.status.success());
    assert!(
        text(&merged_early.stderr).contains("have no completion record yet"),
        "{}",
        text(&merged_early.stderr)
    );
    let workers: Vec<_> = (0..3)
        .map(|i| {
            prep()
                .args([
                    "run",
                    "--plan",
                    &plan_b_arg,
                    "--worker",
                    &format!("{i}/3"),
                    "--jobs",
                    "1",
                    "--quiet",
                ])
                .spawn()
                .unwrap()
        })
        .collect();
    for mut worker in workers {
        assert!(worker.wait().unwrap().success());
    }
    let status = prep_ok(&["status", "--plan", &plan_b_arg]);
    assert!(text(&status.stdout).contains(&format!("{shards} of {shards} shards done")));
    prep_ok(&["merge", "--plan", &plan_b_arg, "--quiet"]);
    assert_same_outputs(&single, &split);
    prep_ok(&["verify", split.to_str().unwrap()]);

    let card: Value =
        serde_json::from_str(&std::fs::read_to_string(split.join("data-card.json")).unwrap())
            .unwrap();
    assert_eq!(card["plan"]["sha256"], sealed["sha256"]);
    assert_eq!(card["throughput"]["workers"], 3);
    assert_eq!(
        card["throughput"]["slices"].as_array().unwrap().len(),
        shards
    );

    // A finished slice rerun computes and writes nothing.
    let mut before = BTreeMap::new();
    mtimes(&split, &mut before);
    let again = prep_ok(&["run", "--plan", &plan_b_arg, "--worker", "1/3"]);
    assert!(
        text(&again.stdout).contains("0 computed"),
        "{}",
        text(&again.stdout)
    );
    let mut after = BTreeMap::new();
    mtimes(&split, &mut after);
    assert_eq!(before, after, "a finished slice rerun changed files");

    // An edited plan is refused by every command.
    let edited =
        std::fs::read_to_string(&plan_b)
            .unwrap()
            .replacen("\"frames\": ", "\"frames\": 1", 1);
    std::fs::write(&plan_b, edited).unwrap();
    for args in [
        vec!["run", "--plan", plan_b_arg.as_str(), "--worker", "0/3"],
        vec!["status", "--plan", plan_b_arg.as_str()],
        vec!["merge", "--plan", plan_b_arg.as_str()],
    ] {
        let out = prep().args(&args).output().unwrap();
        assert!(!out.status.success(), "{args:?} accepted an edited plan");
        assert!(
            text(&out.stderr).contains("edited after `prep plan`"),
            "{}",
            text(&out.stderr)
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn plan_arguments_are_checked() {
    let dir = fresh_dir("scale-out-args");
    let plan = plan_in(&dir);
    let plan = plan.to_str().unwrap();
    let refused = |args: &[&str], says: &str| {
        let out = prep().args(args).output().unwrap();
        assert!(!out.status.success(), "{args:?} was accepted");
        assert!(
            text(&out.stderr).contains(says),
            "{args:?}: {}",
            text(&out.stderr)
        );
    };
    refused(&["run", "--plan", plan, "--worker", "3/3"], "0 <= i < N");
    refused(
        &["run", "--plan", plan, "--source", "elsewhere"],
        "cannot be used with",
    );
    refused(&["run", "--dataset", "libero", "--worker", "0/2"], "--plan");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn status_tells_running_workers_from_stale_ones() {
    let dir = fresh_dir("scale-out-status");
    let plan = plan_in(&dir);
    let sealed: Value = serde_json::from_str(&std::fs::read_to_string(&plan).unwrap()).unwrap();
    let running = dir
        .join(format!(
            ".plan-{}",
            &sealed["sha256"].as_str().unwrap()[..16]
        ))
        .join("running");
    std::fs::create_dir_all(&running).unwrap();
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .unwrap()
        .trim()
        .to_string();
    let now = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap()
        .as_secs();
    // A live process with a fresh heartbeat, a process that is gone, and one silent for an hour.
    let mut alive = std::process::Command::new("sleep")
        .arg("30")
        .spawn()
        .unwrap();
    let mut gone = std::process::Command::new("true").spawn().unwrap();
    gone.wait().unwrap();
    for (worker, pid, updated) in [
        ("0/3", alive.id(), now),
        ("1/3", gone.id(), now),
        ("2/3", alive.id(), now - 3600),
    ] {
        let beat = serde_json::json!({"worker": worker, "host": host, "pid": pid, "started_unix": now - 3600,
            "updated_unix": updated, "shards_done": 0, "shards_total": 2});
        std::fs::write(
            running.join(format!("worker-{}.json", worker.replace('/', "-of-"))),
            beat.to_string(),
        )
        .unwrap();
    }
    let out = prep()
        .args(["status", "--plan", plan.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let said = text(&out.stdout);
    let line = |worker: &str| {
        said.lines()
            .find(|l| l.starts_with(&format!("worker {worker} ")))
            .unwrap()
            .to_string()
    };
    assert!(!line("0/3").contains("STALE"), "{said}");
    assert!(line("1/3").contains("STALE"), "{said}");
    assert!(line("2/3").contains("STALE"), "{said}");
    let _ = alive.kill();
    let _ = alive.wait();
    let _ = std::fs::remove_dir_all(&dir);
}
