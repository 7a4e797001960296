//! Object storage against a real S3 server: moto's, started on loopback by the test, with boto3 (AWS's own
//! client) reading back what a bucket holds. Workers of a plan whose output is `s3://…` — each with its
//! own staging directory, as on two machines — merge to the bytes of a local run of the same plan; a
//! worker killed while its shard's multipart upload is open leaves no shard object, and the rerun
//! completes; a record another worker created first is kept (S3's `If-None-Match: *`); a source in a
//! bucket is mirrored and read, and a plain run publishes its output there.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::{assert_same_outputs, fresh_dir, prep, python_with, text};

const TOOL: &str = "tests/python/s3_tool.py";

/// moto's S3 server on a free loopback port; stopped when dropped.
struct S3 {
    python: &'static str,
    port: u16,
    server: Child,
    stdin: Option<ChildStdin>,
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl S3 {
    fn start() -> Option<S3> {
        let python = python_with(&["moto", "boto3", "flask"])?;
        let port = free_port();
        let mut server = Command::new(python)
            .args([TOOL, "serve", &port.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let stdin = server.stdin.take();
        let mut line = String::new();
        BufReader::new(server.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        assert_eq!(line.trim(), "ready", "moto's server did not start");
        Some(S3 {
            python,
            port,
            server,
            stdin,
        })
    }

    fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// The environment object_store and boto3 read: a test account, the loopback endpoint, plain HTTP.
    fn env(&self, command: &mut Command, endpoint: &str, staging: &Path) {
        command
            .env("AWS_ACCESS_KEY_ID", "testing")
            .env("AWS_SECRET_ACCESS_KEY", "testing")
            .env("AWS_REGION", "us-east-1")
            .env("AWS_ENDPOINT_URL", endpoint)
            .env("AWS_ALLOW_HTTP", "true")
            .env_remove("AWS_PROFILE")
            .env_remove("AWS_SESSION_TOKEN")
            .env("DELTAVLA_STAGING", staging);
    }

    fn prep(&self, staging: &Path) -> Command {
        self.prep_via(&self.endpoint(), staging)
    }

    fn prep_via(&self, endpoint: &str, staging: &Path) -> Command {
        let mut command = prep();
        self.env(&mut command, endpoint, staging);
        command
    }

    fn tool(&self, args: &[&str]) -> String {
        let mut command = Command::new(self.python);
        command.arg(TOOL).args(args);
        self.env(&mut command, &self.endpoint(), Path::new("/nonexistent"));
        let out = command.output().unwrap();
        assert!(
            out.status.success(),
            "s3_tool {args:?}: {}",
            text(&out.stderr)
        );
        text(&out.stdout)
    }

    fn keys(&self, url: &str) -> Vec<String> {
        self.tool(&["ls", url])
            .lines()
            .map(str::to_string)
            .collect()
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        drop(self.stdin.take());
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.server.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.server.kill();
        let _ = self.server.wait();
    }
}

fn ok(command: &mut Command, what: &str) -> Output {
    let out = command.output().unwrap();
    assert!(
        out.status.success(),
        "{what}: {}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    out
}

/// A LIBERO HDF5 source (the embedded sample's files) and a local run of a plan over it, one episode
/// per shard.
fn local_run(root: &Path) -> (PathBuf, PathBuf) {
    let seed = root.join("seed");
    ok(
        prep()
            .args(["plan", "--dataset", "libero", "--engine", "cpu", "--quiet"])
            .arg("--out")
            .arg(&seed),
        "prep plan of the sample",
    );
    let source = seed.join("embedded-sample").join("hdf5");
    assert!(source.is_dir(), "the sample has no HDF5 part");
    let local = root.join("local");
    ok(
        prep().args(plan_args(&source)).arg("--out").arg(&local),
        "local prep plan",
    );
    ok(
        prep()
            .args(["run", "--quiet", "--plan"])
            .arg(local.join("plan.json")),
        "local prep run --plan",
    );
    (source, local)
}

fn plan_args(source: &Path) -> Vec<String> {
    [
        "plan",
        "--dataset",
        "libero",
        "--engine",
        "cpu",
        "--episodes-per-shard",
        "1",
        "--quiet",
        "--source",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([source.display().to_string()])
    .collect()
}

fn worker(s3: &S3, endpoint: &str, staging: &Path, plan: &str, slot: &str) -> Command {
    let mut c = s3.prep_via(endpoint, staging);
    c.args([
        "run", "--plan", plan, "--worker", slot, "--jobs", "1", "--quiet",
    ]);
    c
}

/// What the worker tests start from: moto up, a local run of a plan, and the same plan sealed into
/// `s3://{bucket}/{prefix}` from the staging directory `staging`.
struct Planned {
    s3: S3,
    root: PathBuf,
    local: PathBuf,
    plan: String,
    staging: PathBuf,
}

fn planned_in_bucket(test: &str, bucket: &str, prefix: &str, staging: &str) -> Option<Planned> {
    let s3 = S3::start()?;
    let root = fresh_dir(test);
    let (source, local) = local_run(&root);
    s3.tool(&["mb", &format!("s3://{bucket}")]);
    let staging = root.join(staging);
    ok(
        s3.prep(&staging)
            .args(plan_args(&source))
            .args(["--out", &format!("s3://{bucket}/{prefix}")]),
        "prep plan --out s3://",
    );
    Some(Planned {
        s3,
        root,
        local,
        plan: format!("s3://{bucket}/{prefix}/plan.json"),
        staging,
    })
}

#[test]
fn workers_writing_to_s3_merge_to_the_bytes_of_a_local_run() {
    let Some(Planned {
        s3,
        root,
        local,
        plan,
        staging: planning,
    }) = planned_in_bucket("object-storage-workers", "lab", "libero", "staging-planner")
    else {
        return;
    };
    let plan = plan.as_str();
    assert_eq!(
        std::fs::read(local.join("plan.json")).unwrap(),
        {
            let fetched = root.join("fetched-plan.json");
            s3.tool(&["get", plan, fetched.to_str().unwrap()]);
            std::fs::read(fetched).unwrap()
        },
        "the same options seal the same plan, wherever the output goes"
    );
    let early = s3
        .prep(&planning)
        .args(["merge", "--plan", plan])
        .output()
        .unwrap();
    assert!(!early.status.success(), "nothing is done yet");

    // Two workers with their own staging directories, as on two machines.
    let workers: Vec<Child> = (0..2)
        .map(|i| {
            worker(
                &s3,
                &s3.endpoint(),
                &root.join(format!("staging-{i}")),
                plan,
                &format!("{i}/2"),
            )
            .spawn()
            .unwrap()
        })
        .collect();
    for mut w in workers {
        assert!(w.wait().unwrap().success());
    }
    let status = ok(
        s3.prep(&planning).args(["status", "--plan", plan]),
        "prep status",
    );
    assert!(
        text(&status.stdout).contains("2 of 2 shards done"),
        "{}",
        text(&status.stdout)
    );
    ok(
        s3.prep(&planning)
            .args(["merge", "--plan", plan, "--quiet"]),
        "prep merge",
    );
    let fetched = root.join("fetched");
    s3.tool(&["get-prefix", "s3://lab/libero", fetched.to_str().unwrap()]);
    assert_same_outputs(&local, &fetched);
    ok(
        prep().arg("verify").arg(&fetched),
        "prep verify of the downloaded output",
    );
    assert!(
        s3.tool(&["uploads", "s3://lab/libero"]).trim().is_empty(),
        "every multipart upload was completed"
    );

    // A worker that finds a record another worker created (its shard object gone, so it computes the
    // shard again) keeps that record: the create is refused by the server.
    let keys = s3.keys("s3://lab/libero");
    let record = keys
        .iter()
        .find(|k| k.contains("/done/") && k.ends_with(".json"))
        .unwrap()
        .clone();
    let before = root.join("record-before.json");
    s3.tool(&[
        "get",
        &format!("s3://lab/libero/{record}"),
        before.to_str().unwrap(),
    ]);
    let record_json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&before).unwrap()).unwrap();
    let shard = record_json["entry"]["file"].as_str().unwrap();
    let slot = format!("{}/2", record_json["shard"].as_u64().unwrap() % 2);
    ok(
        s3.prep(&planning).args(["verify", "s3://lab/libero"]),
        "prep verify s3://",
    );
    s3.tool(&["rm", &format!("s3://lab/libero/{shard}")]);
    let broken = s3
        .prep(&planning)
        .args(["verify", "s3://lab/libero"])
        .output()
        .unwrap();
    assert!(
        !broken.status.success(),
        "a deleted shard object is found out"
    );
    assert!(
        text(&broken.stdout).contains(&format!("s3://lab/libero/{shard}: missing")),
        "{}",
        text(&broken.stdout)
    );
    let again = ok(
        &mut worker(
            &s3,
            &s3.endpoint(),
            &root.join("staging-third"),
            plan,
            &slot,
        ),
        "a worker finding the record but not the shard",
    );
    assert!(
        text(&again.stdout).contains("1 committed first by another worker"),
        "{}",
        text(&again.stdout)
    );
    let after = root.join("record-after.json");
    s3.tool(&[
        "get",
        &format!("s3://lab/libero/{record}"),
        after.to_str().unwrap(),
    ]);
    assert_eq!(
        std::fs::read(&before).unwrap(),
        std::fs::read(&after).unwrap()
    );
    ok(
        s3.prep(&planning).args(["verify", "s3://lab/libero"]),
        "prep verify after the shard was computed again",
    );
}

/// A TCP relay to `upstream` that forwards everything until a client sends a request completing a
/// multipart upload (`POST …?uploadId=…`): that request is held back, and the channel says so.
fn stalling_proxy(upstream: u16) -> (u16, mpsc::Receiver<()>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let (tell, told) = mpsc::channel();
    std::thread::spawn(move || {
        for client in listener.incoming().flatten() {
            let tell = tell.clone();
            std::thread::spawn(move || relay(client, upstream, tell));
        }
    });
    (port, told)
}

fn relay(mut client: TcpStream, upstream: u16, tell: mpsc::Sender<()>) {
    let Ok(mut server) = TcpStream::connect(("127.0.0.1", upstream)) else {
        return;
    };
    let (mut back_from, mut back_to) = (server.try_clone().unwrap(), client.try_clone().unwrap());
    std::thread::spawn(move || {
        let _ = std::io::copy(&mut back_from, &mut back_to);
    });
    let mut buffer = vec![0u8; 64 * 1024];
    loop {
        let n = match client.read(&mut buffer) {
            Ok(0) | Err(_) => return,
            Ok(n) => n,
        };
        let chunk = &buffer[..n];
        if let Some(at) = completing_request(chunk) {
            let _ = server.write_all(&chunk[..at]);
            let _ = tell.send(());
            // Hold the connection open and silent until the client is gone.
            let _ = std::io::copy(&mut client, &mut std::io::sink());
            return;
        }
        if server.write_all(chunk).is_err() {
            return;
        }
    }
}

/// Where a `POST` request line naming an `uploadId` starts in `chunk`.
fn completing_request(chunk: &[u8]) -> Option<usize> {
    (0..chunk.len()).find(|&i| {
        chunk[i..].starts_with(b"POST ") && {
            let line = &chunk[i..];
            let end = line
                .windows(2)
                .position(|w| w == b"\r\n")
                .unwrap_or(line.len());
            line[..end].windows(9).any(|w| w == b"uploadId=")
        }
    })
}

#[test]
fn a_worker_killed_mid_upload_leaves_no_shard_object_and_the_rerun_completes() {
    let Some(Planned {
        s3,
        root,
        local,
        plan,
        staging,
    }) = planned_in_bucket("object-storage-killed", "preempted", "run", "staging")
    else {
        return;
    };
    let plan = plan.as_str();
    let (proxy, stalled) = stalling_proxy(s3.port);
    let mut doomed = worker(
        &s3,
        &format!("http://127.0.0.1:{proxy}"),
        &staging,
        plan,
        "0/1",
    )
    .spawn()
    .unwrap();
    stalled
        .recv_timeout(Duration::from_secs(300))
        .expect("the worker never completed an upload");
    doomed.kill().unwrap();
    let _ = doomed.wait();

    let keys = s3.keys("s3://preempted/run");
    assert!(
        !keys.iter().any(|k| k.starts_with("shards/")),
        "a shard object is visible after its upload was cut short: {keys:?}"
    );
    assert!(
        !keys.iter().any(|k| k.contains("/done/")),
        "a record without its shard: {keys:?}"
    );
    let open = s3.tool(&["uploads", "s3://preempted/run"]);
    assert!(
        open.lines().any(|k| k.ends_with(".parquet")),
        "the shard's multipart upload should be open (begun, its parts sent, never completed): {open}"
    );
    let status = s3
        .prep(&staging)
        .args(["status", "--plan", plan])
        .output()
        .unwrap();
    assert!(!status.status.success());
    assert!(
        text(&status.stdout).contains("missing"),
        "{}",
        text(&status.stdout)
    );

    let rerun = ok(
        &mut worker(&s3, &s3.endpoint(), &staging, plan, "0/1"),
        "the rerun of the killed worker",
    );
    assert!(
        text(&rerun.stdout).contains("2 computed"),
        "{}",
        text(&rerun.stdout)
    );
    ok(
        s3.prep(&staging).args(["merge", "--plan", plan, "--quiet"]),
        "prep merge",
    );
    let fetched = root.join("fetched");
    s3.tool(&[
        "get-prefix",
        "s3://preempted/run",
        fetched.to_str().unwrap(),
    ]);
    assert_same_outputs(&local, &fetched);
}

#[test]
fn a_source_in_s3_is_mirrored_and_a_plain_run_publishes_to_s3() {
    let Some(s3) = S3::start() else { return };
    let root = fresh_dir("object-storage-source");
    let (source, _) = local_run(&root);
    let plain_local = root.join("plain-local");
    let args = |c: &mut Command| {
        c.args([
            "run",
            "--dataset",
            "libero",
            "--engine",
            "cpu",
            "--episodes-per-shard",
            "1",
            "--quiet",
        ]);
    };
    let mut local_run = prep();
    args(&mut local_run);
    ok(
        local_run
            .arg("--source")
            .arg(&source)
            .arg("--out")
            .arg(&plain_local),
        "plain local run",
    );
    s3.tool(&["mb", "s3://data"]);
    s3.tool(&[
        "put-dir",
        source.to_str().unwrap(),
        "s3://data/libero_sample",
    ]);
    let staging = root.join("staging");
    let remote_run = || {
        let mut c = s3.prep(&staging);
        args(&mut c);
        c.args([
            "--source",
            "s3://data/libero_sample",
            "--out",
            "s3://data/labelled",
        ]);
        c
    };
    let first = ok(&mut remote_run(), "prep run --source s3:// --out s3://");
    assert!(
        text(&first.stdout).contains("published to s3://data/labelled"),
        "{}",
        text(&first.stdout)
    );
    let fetched = root.join("fetched");
    s3.tool(&[
        "get-prefix",
        "s3://data/labelled",
        fetched.to_str().unwrap(),
    ]);
    // The shards and their manifest are the local run's bytes; the card names the bucket as the source.
    for name in common::outputs(&plain_local)
        .keys()
        .filter(|n| !n.starts_with("data-card"))
    {
        assert_eq!(
            std::fs::read(plain_local.join(name)).unwrap(),
            std::fs::read(fetched.join(name)).unwrap(),
            "{name}"
        );
    }
    let card = common::read_card(&fetched).to_string();
    assert!(card.contains("s3://data/libero_sample"), "{card}");
    assert!(
        !card.contains(staging.to_str().unwrap()),
        "the card names the staging copy"
    );

    let again = ok(&mut remote_run(), "the rerun");
    assert!(
        text(&again.stdout).contains("0 files uploaded"),
        "{}",
        text(&again.stdout)
    );
    assert!(
        text(&again.stdout).contains("up to date"),
        "{}",
        text(&again.stdout)
    );

    // A plan over the bucket records the episodes by their URLs.
    ok(
        s3.prep(&staging)
            .args(["plan", "--dataset", "libero", "--engine", "cpu", "--quiet"])
            .args([
                "--source",
                "s3://data/libero_sample",
                "--out",
                "s3://data/planned",
            ]),
        "prep plan --source s3://",
    );
    let plan_file = root.join("planned.json");
    s3.tool(&[
        "get",
        "s3://data/planned/plan.json",
        plan_file.to_str().unwrap(),
    ]);
    let plan: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&plan_file).unwrap()).unwrap();
    for episode in plan["plan"]["episodes"].as_array().unwrap() {
        let path = episode["path"].as_str().unwrap();
        assert!(path.starts_with("s3://data/libero_sample/"), "{path}");
    }
}
