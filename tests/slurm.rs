//! A real Slurm run: a one-node cluster on loopback (slurmctld + slurmd from Debian's slurm-wlm, munge,
//! `proctrack/linuxproc`, no cgroups) runs `sbatch --array=0-3` of the shipped template
//! `deploy/slurm/prep-array.sbatch`; one array task's `prep` is killed with SIGKILL mid-shard, the task
//! is requeued and finishes; `prep merge` then gives the bytes of the same plan run in one process.
//!
//! Needs root (munge's key) and `slurmctld`, `slurmd`, `munged`, `sbatch`; .ci/run installs them and
//! under CI=true their absence fails.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{assert_same_outputs, copy_dir, fresh_dir, prep, text};

fn tool(name: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {name}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

fn have_slurm() -> bool {
    let tools = [
        "slurmctld",
        "slurmd",
        "munged",
        "sbatch",
        "squeue",
        "scontrol",
    ];
    let root = Command::new("id")
        .arg("-u")
        .output()
        .map(|o| text(&o.stdout).trim() == "0")
        .unwrap_or(false);
    if tools.iter().all(|t| tool(t)) && root {
        return true;
    }
    assert!(
        std::env::var("CI").map(|v| v != "true").unwrap_or(true),
        "CI must have Slurm and munge as root (.ci/run installs slurm-wlm and munge)"
    );
    eprintln!("skipping: needs root and slurm-wlm + munge (apt-get install slurm-wlm munge)");
    false
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn sh(script: &str) -> String {
    let out = Command::new("sh").args(["-c", script]).output().unwrap();
    assert!(out.status.success(), "{script}: {}", text(&out.stderr));
    text(&out.stdout).trim().to_string()
}

/// munged with a key, started once (an already running one is kept).
fn start_munge() {
    if Command::new("sh")
        .args(["-c", "munge -n | unmunge >/dev/null 2>&1"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
    {
        return;
    }
    sh("mkdir -p /etc/munge /run/munge /var/log/munge /var/lib/munge && \
        ( [ -s /etc/munge/munge.key ] || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 2>/dev/null ) && \
        chown -R munge: /etc/munge /run/munge /var/log/munge /var/lib/munge && chmod 400 /etc/munge/munge.key && \
        (munged --force 2>/dev/null || true)");
    let deadline = Instant::now() + Duration::from_secs(20);
    while !Command::new("sh")
        .args(["-c", "munge -n | unmunge >/dev/null 2>&1"])
        .status()
        .unwrap()
        .success()
    {
        assert!(Instant::now() < deadline, "munged did not start");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// slurmctld + slurmd on this host, with every file under `dir`; stopped when dropped.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        start_munge();
        let host = sh("hostname -s");
        let cpus = sh("nproc");
        let memory: u64 = sh("free -m | awk '/^Mem:/ {print $2}'").parse().unwrap();
        let conf = dir.join("slurm.conf");
        for sub in ["state", "spool", "log"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        let d = dir.display();
        let config = format!(
            "ClusterName=deltavla\nSlurmctldHost={host}\nSlurmctldPort={}\nSlurmdPort={}\n\
             AuthType=auth/munge\nProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\nSelectType=select/cons_tres\nSelectTypeParameters=CR_Core\n\
             StateSaveLocation={d}/state\nSlurmdSpoolDir={d}/spool\nSlurmctldPidFile={d}/slurmctld.pid\n\
             SlurmdPidFile={d}/slurmd.pid\nSlurmctldLogFile={d}/log/slurmctld.log\nSlurmdLogFile={d}/log/slurmd.log\n\
             SlurmUser=root\nReturnToService=2\nMpiDefault=none\n\
             NodeName={host} CPUs={cpus} RealMemory={}\n\
             PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            free_port(),
            free_port(),
            memory.saturating_sub(512).max(256)
        );
        std::fs::write(&conf, config).unwrap();
        let cluster = Cluster {
            dir: dir.to_path_buf(),
            conf: conf.clone(),
        };
        for daemon in ["slurmctld", "slurmd"] {
            let status = Command::new(daemon).arg("-f").arg(&conf).status().unwrap();
            assert!(status.success(), "{daemon} did not start");
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let state = cluster
                .command("sinfo")
                .args(["-h", "-o", "%t"])
                .output()
                .unwrap();
            if text(&state.stdout).trim() == "idle" {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "the node did not become idle: {}{}",
                text(&state.stdout),
                std::fs::read_to_string(dir.join("log/slurmctld.log")).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(500));
        }
        cluster
    }

    fn command(&self, name: &str) -> Command {
        let mut command = Command::new(name);
        command.env("SLURM_CONF", &self.conf);
        command
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for pid_file in ["slurmd.pid", "slurmctld.pid"] {
            if let Ok(pid) = std::fs::read_to_string(self.dir.join(pid_file)) {
                let _ = Command::new("kill").arg(pid.trim()).status();
            }
        }
    }
}

fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_slurm_array_with_a_killed_task_merges_to_the_single_machine_bytes() {
    if !have_slurm() {
        return;
    }
    let root = fresh_dir("slurm");
    let cluster = Cluster::start(&root.join("cluster"));
    // Four shards; the motion stage at 448² on the CPU references makes each take seconds, so the kill
    // lands mid-shard.
    let single = root.join("single");
    let planned = prep()
        .args([
            "plan",
            "--dataset",
            "libero",
            "--engine",
            "cpu",
            "--episodes-per-shard",
            "1",
            "--tracker",
            "lk",
            "--motion-resolution",
            "448",
            "--quiet",
            "--out",
        ])
        .arg(&single)
        .output()
        .unwrap();
    assert!(planned.status.success(), "{}", text(&planned.stderr));
    let cluster_out = root.join("on-slurm");
    copy_dir(&single, &cluster_out);
    let plan = cluster_out.join("plan.json");

    let template = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/slurm/prep-array.sbatch");
    let logs = root.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let submitted = cluster
        .command("sbatch")
        .args(["--parsable", "--array=0-3", "--requeue"])
        .arg(format!("--output={}/%A_%a.out", logs.display()))
        .arg(&template)
        .arg(&plan)
        .env("PREP", env!("CARGO_BIN_EXE_prep"))
        .env("PREP_JOBS", "1")
        .output()
        .unwrap();
    assert!(submitted.status.success(), "{}", text(&submitted.stderr));
    let job = text(&submitted.stdout).trim().to_string();
    let submitted_at = Instant::now();

    // Kill task 1's prep as soon as it has begun its shard, and check its shard was not committed.
    let sealed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&plan).unwrap()).unwrap();
    let short = &sealed["sha256"].as_str().unwrap()[..16];
    let records = cluster_out.join(format!(".plan-{short}"));
    let heartbeat = records.join("running/worker-1-of-4.json");
    wait_for("task 1's heartbeat", Duration::from_secs(120), || {
        heartbeat.exists()
    });
    let beat: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&heartbeat).unwrap()).unwrap();
    let pid = beat["pid"].as_u64().unwrap().to_string();
    assert!(Command::new("kill")
        .args(["-9", &pid])
        .status()
        .unwrap()
        .success());
    assert!(
        !records.join("done/shard-00001.json").exists(),
        "task 1 finished before it could be killed"
    );
    // Once Slurm has seen the task fail, requeue it.
    let task = format!("{job}_1");
    wait_for(
        "the killed task to leave the queue",
        Duration::from_secs(120),
        || {
            let queued = cluster
                .command("squeue")
                .args(["-h", "-j", &task])
                .output()
                .unwrap();
            text(&queued.stdout).trim().is_empty()
        },
    );
    let requeued = cluster
        .command("scontrol")
        .args(["requeue", &task])
        .output()
        .unwrap();
    assert!(requeued.status.success(), "{}", text(&requeued.stderr));
    // Slurm holds a requeued job back for a while (its begin time); let it start now.
    let now = cluster
        .command("scontrol")
        .args(["update", &format!("JobId={task}"), "StartTime=now"])
        .output()
        .unwrap();
    assert!(now.status.success(), "{}", text(&now.stderr));
    let requeued_at = Instant::now();
    wait_for("every shard", Duration::from_secs(300), || {
        prep()
            .args(["status", "--plan"])
            .arg(&plan)
            .output()
            .unwrap()
            .status
            .success()
    });
    eprintln!(
        "[slurm test] every shard done {:.1} s after the requeue, {:.1} s after the submission",
        requeued_at.elapsed().as_secs_f64(),
        submitted_at.elapsed().as_secs_f64()
    );
    wait_for("the array to finish", Duration::from_secs(60), || {
        let queued = cluster
            .command("squeue")
            .args(["-h", "-j", &job])
            .output()
            .unwrap();
        text(&queued.stdout).trim().is_empty()
    });
    let merged = prep()
        .args(["merge", "--quiet", "--plan"])
        .arg(&plan)
        .output()
        .unwrap();
    assert!(merged.status.success(), "{}", text(&merged.stderr));

    let local = prep()
        .args(["run", "--quiet", "--plan"])
        .arg(single.join("plan.json"))
        .output()
        .unwrap();
    assert!(local.status.success(), "{}", text(&local.stderr));
    assert_same_outputs(&single, &cluster_out);
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cluster_out.join("data-card.json")).unwrap())
            .unwrap();
    assert_eq!(card["throughput"]["workers"], 4);
    drop(cluster);
    let _ = std::fs::remove_dir_all(&root);
}
