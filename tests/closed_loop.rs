//! Closed-loop evaluation end to end: a tiny run trained on the embedded sample is served by
//! `train serve`; openpi's own client (PyPI `openpi-client`) gets well-formed chunks, error replies for
//! bad requests and the same chunk `Policy::act` computes in-process; the served preprocessing gives the
//! training loader's pixels; eval/libero_eval.py drives the LIBERO simulator against the server and
//! writes success.json; its scripted policy (privileged object poses) reaches a success through the same
//! loop; and `train` with `eval.closed_loop_every` evaluates each checkpoint and keeps the best.
//!
//! The simulator side needs the Python environment eval/install.sh builds (`LIBERO_PYTHON`, default
//! `~/.cache/deltavla/libero-venv/bin/python`); .ci/run builds it, and under CI=true its absence fails.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;

use common::{fresh_dir, sample_shards, text};
use deltavla_core::schema::{camera, column};
use deltavla_trainer::data::{read_episode, DatasetIndex, FrameSize, Wanted};
use deltavla_trainer::{Backend, CheckpointChoice, Frame, FrameOrientation, Observation, Policy};
use serde_json::Value;

/// The Python with the simulator and openpi's client, or None outside CI when it is not installed.
fn libero_python() -> Option<PathBuf> {
    let python = std::env::var_os("LIBERO_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            let home = std::env::var_os("HOME").unwrap_or_default();
            Path::new(&home).join(".cache/deltavla/libero-venv/bin/python")
        });
    let ok = Command::new(&python)
        .args(["-c", "import openpi_client, robosuite, libero.libero"])
        .env("MUJOCO_GL", "egl")
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        return Some(python);
    }
    assert!(
        std::env::var("CI").map(|v| v != "true").unwrap_or(true),
        "CI must have the LIBERO simulator at {} (.ci/run runs eval/install.sh)",
        python.display()
    );
    eprintln!(
        "skipping: no LIBERO simulator at {} (bash eval/install.sh {})",
        python.display(),
        python
            .parent()
            .and_then(Path::parent)
            .unwrap_or(Path::new(""))
            .display()
    );
    None
}

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A manifest training every stage for a few steps, with the wrist camera and the state on.
fn manifest(dir: &Path, shards: &Path, extra: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("m.toml");
    let text = format!(
        "[data]\nshards = [\"{}\"]\nimage_size = 32\nchunk = 8\neval_episodes = 1\n\n\
         [model]\ndim = 32\ndepth = 1\nheads = 2\npatch = 8\nregion_tokens = 8\nworld_tokens = 9\n\
         policy_depth = 1\nproprioception = true\nwrist_camera = true\n\n\
         [train]\nbatch_size = 8\npwke_steps = 8\nlwvq_steps = 8\npolicy_steps = 8\nseed = 5\n\n\
         [output]\ncheckpoint_dir = \"{}\"\nlog_dir = \"{}\"\ncheckpoint_every = 4\n{extra}",
        shards.display(),
        dir.join("checkpoints").display(),
        dir.join("logs").display()
    );
    std::fs::write(&path, text).unwrap();
    path
}

fn train(manifest: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_train"))
        .args(["--manifest", manifest.to_str().unwrap()])
        .env("BURN_DEVICE", "flex")
        .output()
        .unwrap()
}

/// The embedded sample's shards and a run trained on them, made once per test process.
fn trained_run() -> &'static (PathBuf, PathBuf) {
    static RUN: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = fresh_dir("closed-loop-run");
        let shards = sample_shards(&dir, &[]);
        let trained = train(&manifest(&dir.join("run"), &shards, ""));
        assert!(trained.status.success(), "{}", text(&trained.stderr));
        (shards, dir.join("run"))
    })
}

/// A `train serve` process and the port it printed; killed when dropped.
struct Served {
    child: Child,
    port: u16,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(run: &Path, extra: &[&str]) -> Served {
    let mut child = Command::new(env!("CARGO_BIN_EXE_train"))
        .args(["serve", "--run", run.to_str().unwrap(), "--port", "0"])
        .args(extra)
        .env("BURN_DEVICE", "flex")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line
        .trim()
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("train serve printed {line:?}, not its address"));
    Served { child, port }
}

fn json_file(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn first_instruction(shards: &Path) -> String {
    let index = DatasetIndex::open(&[shards.to_path_buf()]).unwrap();
    index.episodes[0].instruction.clone()
}

#[test]
fn openpi_client_gets_the_policys_chunks_and_error_replies() {
    let Some(python) = libero_python() else {
        return;
    };
    let (shards, run) = trained_run();
    let served = serve(run, &[]);
    let out = fresh_dir("openpi-client");
    let prompt = first_instruction(shards);
    let checked = Command::new(&python)
        .arg(repo().join("tests/python/openpi_client_check.py"))
        .arg(served.port.to_string())
        .arg(&out)
        .arg(&prompt)
        .output()
        .unwrap();
    assert!(checked.status.success(), "{}", text(&checked.stderr));
    let result: Value = serde_json::from_str(text(&checked.stdout).trim()).unwrap();
    let metadata = &result["metadata"];
    let record = json_file(&run.join("logs/run.json"));
    let chunk = record["manifest"]["data"]["chunk"].as_u64().unwrap();
    let action_dim = record["action_dim"].as_u64().unwrap();
    assert_eq!(metadata["chunk"].as_u64(), Some(chunk));
    assert_eq!(metadata["state_dim"], record["state_dim"]);
    assert_eq!(metadata["frame_size"], record["frame_size"]);
    assert_eq!(metadata["frames"], "libero-sim");
    assert_eq!(result["shape"], serde_json::json!([chunk, action_dim]));
    assert_eq!(result["dtype"], "<f4");
    assert_eq!(result["finite"], true);
    assert!(result["server_timing"]["infer_ms"].as_f64().unwrap() > 0.0);
    // Every bad request got an error reply naming what was wrong, and the server kept serving.
    let expected = [
        ("nan_state", "observation/state: value 0 is NaN"),
        ("short_state", "observation/state"),
        ("missing_prompt", "missing key prompt"),
        ("empty_prompt", "prompt: empty"),
        ("missing_image", "missing key observation/image"),
        ("flat_image", "H × W × 3"),
        ("float_image", "dtype <f4"),
        ("missing_wrist_image", "observation/wrist_image: missing"),
        ("missing_state", "observation/state: missing"),
    ];
    let errors = result["errors"].as_object().unwrap();
    assert_eq!(errors.len(), expected.len());
    for (case, says) in expected {
        let reply = errors[case]
            .as_str()
            .unwrap_or_else(|| panic!("{case}: no error reply"));
        assert!(
            reply.contains(says),
            "{case}: {reply:?} should say {says:?}"
        );
    }
    assert_eq!(result["same_after_errors"], true);
    assert_eq!(result["same_on_a_new_connection"], true);

    // The served chunk is what the Rust API computes for the same observation.
    let [h, w] = [0, 1].map(|i| metadata["frame_size"][i].as_u64().unwrap() as usize);
    let floats = |name: &str| -> Vec<f32> {
        std::fs::read(out.join(name))
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let frame = |name: &str| Frame {
        height: h,
        width: w,
        rgb: std::fs::read(out.join(name)).unwrap(),
    };
    let policy = Policy::load(
        run,
        CheckpointChoice::Latest,
        FrameOrientation::LiberoSim,
        None,
    )
    .unwrap();
    let actions = policy
        .act(&Observation {
            image: frame("image.bin"),
            wrist_image: Some(frame("wrist_image.bin")),
            state: Some(floats("state.bin")),
            prompt,
        })
        .unwrap();
    assert_eq!(actions.values, floats("actions.bin"));
}

/// Reads one shard frame of `column` (PNG) as interleaved RGB.
fn shard_frame(shards: &Path, column: &str, row: usize) -> Frame {
    use arrow_array::{Array, BinaryArray};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let file = std::fs::File::open(common::first_shard(shards)).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batch = reader.into_iter().next().unwrap().unwrap();
    let frames = batch
        .column_by_name(column)
        .unwrap()
        .as_any()
        .downcast_ref::<BinaryArray>()
        .unwrap();
    let decoded = image::load_from_memory(frames.value(row))
        .unwrap()
        .to_rgb8();
    Frame {
        height: decoded.height() as usize,
        width: decoded.width() as usize,
        rgb: decoded.into_raw(),
    }
}

#[test]
fn served_frames_reach_the_model_as_the_training_loader_gives_them() {
    let (shards, run) = trained_run();
    let index = DatasetIndex::open(std::slice::from_ref(shards)).unwrap();
    let entry = &index.episodes[0];
    let size = json_file(&run.join("logs/run.json"))["manifest"]["data"]["image_size"]
        .as_u64()
        .unwrap() as usize;
    let wanted = Wanted {
        labels: false,
        actions: false,
        state: false,
        wrist: true,
        future_labels: false,
    };
    let loaded = read_episode(&index, entry, FrameSize::bilinear(size), wanted).unwrap();
    let plane = 3 * size * size;
    for (camera, served, orientation) in [
        (camera::MAIN, &loaded.images, FrameOrientation::LiberoSim),
        (
            camera::WRIST,
            &loaded.wrist_images,
            FrameOrientation::Upright,
        ),
    ] {
        let column = column::image(camera);
        let column = column.as_str();
        let policy = Policy::load(run, CheckpointChoice::Latest, orientation, None).unwrap();
        let upright = shard_frame(shards, column, 0);
        // A simulator render is upside down: turn the stored frame back, pixel by pixel (not with the
        // function under test), and let the server turn it again.
        let sent = match orientation {
            FrameOrientation::LiberoSim => {
                let mut turned = upright.clone();
                let pixels = upright.height * upright.width;
                for p in 0..pixels {
                    turned.rgb[3 * p..3 * p + 3]
                        .copy_from_slice(&upright.rgb[3 * (pixels - 1 - p)..3 * (pixels - p)]);
                }
                turned
            }
            FrameOrientation::Upright => upright,
        };
        let model_frame = policy.model_frame(&sent, column).unwrap();
        assert_eq!(model_frame, served[..plane], "{column}");
    }
}

/// Runs eval/libero_eval.py with `args`; returns its success.json.
fn libero_eval(python: &Path, out: &Path, args: &[&str]) -> Value {
    let ran = Command::new(python)
        .arg(repo().join("eval/libero_eval.py"))
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        ran.status.success(),
        "libero_eval.py {args:?}: {}\n{}",
        text(&ran.stdout),
        text(&ran.stderr)
    );
    json_file(&out.join("success.json"))
}

#[test]
fn libero_eval_drives_the_simulator_against_the_served_policy() {
    let Some(python) = libero_python() else {
        return;
    };
    let (_, run) = trained_run();
    let served = serve(run, &[]);
    let out = fresh_dir("libero-eval-smoke");
    let (budget, replan) = (10, 5);
    let port = served.port.to_string();
    let success = libero_eval(
        &python,
        &out,
        &[
            "--port",
            &port,
            "--suites",
            "libero_spatial",
            "--tasks",
            "0",
            "--trials",
            "1",
            "--max-steps",
            &budget.to_string(),
            "--replan-steps",
            &replan.to_string(),
            "--video",
            "gif",
        ],
    );
    let record = json_file(&run.join("logs/run.json"));
    let suite = &success["suites"]["libero_spatial"];
    assert_eq!(suite["trials"], 1);
    let trial = &suite["tasks"][0]["trials"][0];
    assert!(trial.get("error").is_none(), "{trial}");
    let steps = trial["steps"].as_u64().unwrap();
    // A policy that has not solved the task has used the whole budget.
    if trial["success"] == false {
        assert_eq!(steps, budget);
    }
    assert!(steps <= budget);
    assert_eq!(success["errors"], 0);
    // The simulator rendered at the stored frames' size, read from the server's metadata.
    assert_eq!(success["config"]["resolution"], record["frame_size"][0]);
    assert_eq!(
        success["server_metadata"]["chunk"],
        record["manifest"]["data"]["chunk"]
    );
    let latency = &success["latency"];
    assert_eq!(
        latency["requests"].as_u64().unwrap(),
        steps.div_ceil(replan)
    );
    assert_eq!(latency["chunk_length"], record["manifest"]["data"]["chunk"]);
    assert!(latency["actions_per_s"].as_f64().unwrap() > 0.0);
    let gif = out.join("videos/libero_spatial_0_0.gif");
    assert!(
        std::fs::metadata(&gif)
            .map(|m| m.len() > 0)
            .unwrap_or(false),
        "{}",
        gif.display()
    );
}

#[test]
fn the_scripted_policy_reaches_a_success_through_the_client() {
    let Some(python) = libero_python() else {
        return;
    };
    let out = fresh_dir("libero-eval-scripted");
    let success = libero_eval(
        &python,
        &out,
        &[
            "--policy",
            "scripted",
            "--suites",
            "libero_object",
            "--tasks",
            "6",
            "--trials",
            "1",
        ],
    );
    let trial = &success["suites"]["libero_object"]["tasks"][0]["trials"][0];
    assert_eq!(trial["success"], true, "{trial}");
    assert!(
        trial["steps"].as_u64().unwrap()
            < success["config"]["max_steps"]["libero_object"]
                .as_u64()
                .unwrap()
    );
    assert_eq!(success["success_rate"], 1.0);
}

#[test]
fn train_evaluates_checkpoints_in_the_simulator_and_keeps_the_best() {
    let Some(python) = libero_python() else {
        return;
    };
    let (shards, _) = trained_run();
    let dir = fresh_dir("closed-loop-train");
    let every = 4;
    let eval = format!(
        "\n[eval]\nclosed_loop_every = {every}\npython = \"{}\"\nscript = \"{}\"\nsuites = [\"libero_spatial\"]\ntasks = [0]\ntrials = 1\nmax_steps = 5\n",
        python.display(),
        repo().join("eval/libero_eval.py").display()
    );
    let trained = train(&manifest(&dir, shards, &eval));
    assert!(trained.status.success(), "{}", text(&trained.stderr));
    let lines: Vec<Value> = std::fs::read_to_string(dir.join("logs/closed_loop.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let record = json_file(&dir.join("logs/run.json"));
    let steps = record["manifest"]["train"]["policy_steps"]
        .as_u64()
        .unwrap();
    let evaluated: Vec<u64> = lines.iter().map(|l| l["step"].as_u64().unwrap()).collect();
    assert_eq!(
        evaluated,
        (1..=steps / every).map(|i| i * every).collect::<Vec<_>>()
    );
    for line in &lines {
        let success = json_file(Path::new(line["success_json"].as_str().unwrap()));
        assert_eq!(success["success_rate"], line["success_rate"]);
    }
    // The best is the first step with the highest rate (ties keep the earlier one).
    let best_rate = lines
        .iter()
        .map(|l| l["success_rate"].as_f64().unwrap())
        .fold(f64::MIN, f64::max);
    let best_step = lines
        .iter()
        .find(|l| l["success_rate"].as_f64().unwrap() == best_rate)
        .unwrap()["step"]
        .as_u64()
        .unwrap();
    let kept = json_file(&dir.join("checkpoints/policy/best/best.json"));
    assert_eq!(kept["step"].as_u64(), Some(best_step));
    let policy = Policy::load(
        &dir,
        CheckpointChoice::Best,
        FrameOrientation::LiberoSim,
        None,
    )
    .unwrap();
    assert_eq!(policy.checkpoint().1 as u64, best_step);
    let missing = Policy::load(
        &dir,
        CheckpointChoice::Step(3),
        FrameOrientation::LiberoSim,
        None,
    );
    let message = missing.err().unwrap().to_string();
    assert!(message.contains("this run has: best, step-"), "{message}");
}

#[test]
fn train_serve_refuses_what_it_cannot_serve_by_name() {
    let (_, run) = trained_run();
    let serve_with = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_train"))
            .arg("serve")
            .args(args)
            .env("BURN_DEVICE", "flex")
            .output()
            .unwrap();
        assert!(!out.status.success(), "train serve {args:?} succeeded");
        text(&out.stderr)
    };
    let nowhere = fresh_dir("serve-nowhere");
    let said = serve_with(&["--run", nowhere.to_str().unwrap()]);
    assert!(
        said.contains("no run.json here") && said.contains(nowhere.to_str().unwrap()),
        "{said}"
    );
    let said = serve_with(&["--run", run.to_str().unwrap(), "--checkpoint", "3"]);
    assert!(
        said.contains("step-00000003") && said.contains("this run has:"),
        "{said}"
    );
    let said = serve_with(&["--run", run.to_str().unwrap(), "--checkpoint", "newest"]);
    assert!(said.contains("a step number, `latest` or `best`"), "{said}");
    // A port in use is an error naming the address, not a silent second server.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port().to_string();
    let said = serve_with(&["--run", run.to_str().unwrap(), "--port", &port]);
    assert!(said.contains(&format!("127.0.0.1:{port}")), "{said}");
}

#[test]
fn the_policy_acts_alike_on_burns_cpu_and_wgpu_backends() {
    let (shards, run) = trained_run();
    let index = DatasetIndex::open(std::slice::from_ref(shards)).unwrap();
    let wanted = Wanted {
        labels: false,
        actions: false,
        state: true,
        wrist: false,
        future_labels: false,
    };
    let entry = &index.episodes[0];
    let loaded = read_episode(&index, entry, FrameSize::bilinear(8), wanted).unwrap();
    let state_dim = loaded.state.len() / loaded.frames;
    let observation = Observation {
        image: shard_frame(shards, &column::image(camera::MAIN), 0),
        wrist_image: Some(shard_frame(shards, &column::image(camera::WRIST), 0)),
        state: Some(loaded.state[..state_dim].to_vec()),
        prompt: entry.instruction.clone(),
    };
    let act = |backend| {
        Policy::load(
            run,
            CheckpointChoice::Latest,
            FrameOrientation::Upright,
            Some(backend),
        )
        .unwrap()
        .act(&observation)
        .unwrap()
        .values
    };
    let (cpu, wgpu) = (act(Backend::Cpu), act(Backend::Wgpu));
    let worst = cpu
        .iter()
        .zip(&wgpu)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    eprintln!("[closed-loop] largest action difference, Flex vs wgpu: {worst:e}");
    // Measured 3.6e-7 on lavapipe (the same ops in another summation order); 1e-4 leaves room for
    // other adapters and still catches a wrong preprocessing or weight load, which moves actions by O(0.1).
    assert!(worst < 1e-4, "Flex and wgpu actions differ by {worst}");
}
