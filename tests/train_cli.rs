//! `train --manifest`: manifests are checked strictly, shards are verified before use, all three stages
//! train on the tiny shards, losses fall, two runs give identical metrics, and a killed run resumes to the
//! same metrics as an uninterrupted one.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::Duration;

use common::{fresh_dir, sample_shards, text};
use deltavla_kernels::testing::fixtures::{as_usize, Consumer, Manifest};

fn train_command(manifest: &Path, resume: bool) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_train"));
    command.args(["--manifest", manifest.to_str().unwrap()]);
    if resume {
        command.arg("--resume");
    }
    // Keep Burn from initialising a wgpu device for CPU runs.
    command.env("BURN_DEVICE", "flex");
    command
}

fn train(manifest: &Path, resume: bool) -> Output {
    train_command(manifest, resume).output().unwrap()
}

/// Tiny shards from the embedded sample, made once per test process.
fn shards() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| sample_shards(&fresh_dir("train-shards"), &[]))
}

/// Shards of the embedded sample in `dir/shards`, labelled with the models in `weights` (CPU engine).
fn labelled_shards(dir: &Path, weights: &Path, extra: &[&str]) -> PathBuf {
    let mut args = vec!["--weights", weights.to_str().unwrap()];
    args.extend_from_slice(extra);
    sample_shards(dir, &args)
}

/// A small manifest for tests: every stage, 24 steps, checkpoints every 8.
fn manifest_in(dir: &Path, shards: &Path, extra: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("m.toml");
    let text = format!(
        "[data]\nshards = [\"{}\"]\nimage_size = 32\nchunk = 8\neval_episodes = 1\n\n\
         [model]\ndim = 32\ndepth = 1\nheads = 2\npatch = 8\nregion_tokens = 8\nworld_tokens = 9\npolicy_depth = 1\n\n\
         [train]\nbatch_size = 8\npwke_steps = 24\nlwvq_steps = 24\npolicy_steps = 24\nseed = 3\n\n\
         [optimizer]\nlr = 2e-3\nlwvq_lr = 2e-3\nwarmup_steps = 2\n\n\
         [output]\ncheckpoint_dir = \"{}\"\nlog_dir = \"{}\"\ncheckpoint_every = 8\n{extra}",
        shards.display(),
        dir.join("checkpoints").display(),
        dir.join("logs").display()
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// Rewrites the manifest at `path` with `edit` applied to its text.
fn edit_manifest(path: &Path, edit: impl FnOnce(String) -> String) {
    let text_of = std::fs::read_to_string(path).unwrap();
    std::fs::write(path, edit(text_of)).unwrap();
}

/// The metric lines of every stage without the timing field (the only one allowed to differ).
fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    let mut all = Vec::new();
    for stage in ["pwke", "lwvq", "policy"] {
        let text = std::fs::read_to_string(dir.join("logs").join(format!("{stage}.jsonl")))
            .unwrap_or_default();
        for line in text.lines() {
            let mut value: serde_json::Value = serde_json::from_str(line).unwrap();
            value.as_object_mut().unwrap().remove("samples_per_s");
            all.push(value);
        }
    }
    all
}

/// The latest checkpoint of `stage`: (its step, whether the stage finished there, its directory).
fn latest_checkpoint(checkpoints: &Path, stage: &str) -> Option<(u64, bool, PathBuf)> {
    let dir = checkpoints.join(stage);
    let latest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("latest.json")).ok()?).ok()?;
    let step_dir = dir.join(latest["directory"].as_str()?);
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(step_dir.join("state.json")).ok()?).ok()?;
    Some((state["step"].as_u64()?, state["finished"] == true, step_dir))
}

/// A Burn record with every parameter's id blanked: Burn draws a random 64-bit id for each parameter
/// when a module is built (it names the parameter, it is not trained state), so two runs' records differ
/// there and only there. The id is the 9 bytes (a MessagePack u64) after each `param_id` key.
fn without_param_ids(mut record: Vec<u8>) -> Vec<u8> {
    let key = b"param_id";
    let mut at = 0;
    while let Some(found) = record[at..].windows(key.len()).position(|w| w == key) {
        let start = at + found + key.len();
        let end = (start + 9).min(record.len());
        record[start..end].fill(0);
        at = end;
    }
    record
}

/// The bytes of every stage's final model checkpoint, by stage. (The optimiser's record is a map keyed
/// by those random ids, serialised in hash order, so its bytes differ between any two runs; identical
/// metrics after a resume show its state came back.)
fn final_checkpoints(run: &Path) -> Vec<(String, Vec<u8>)> {
    ["pwke", "lwvq", "policy"]
        .iter()
        .map(|stage| {
            let (_, finished, dir) = latest_checkpoint(&run.join("checkpoints"), stage).unwrap();
            assert!(finished, "{stage} finished");
            let read = |f: &str| without_param_ids(std::fs::read(dir.join(f)).unwrap());
            (stage.to_string(), read("model.bpk"))
        })
        .collect()
}

/// `logs/eval.json` without its timing fields (the only ones allowed to differ).
fn eval_without_timing(run: &Path) -> serde_json::Value {
    let mut eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("logs/eval.json")).unwrap())
            .unwrap();
    for timing in ["actions_per_s", "latency_ms_per_inference"] {
        eval.as_object_mut().unwrap().remove(timing);
    }
    eval
}

fn mean_loss(lines: &[serde_json::Value]) -> f64 {
    lines
        .iter()
        .map(|l| l["terms"]["loss"].as_f64().unwrap())
        .sum::<f64>()
        / lines.len() as f64
}

#[test]
fn all_three_stages_train_reproducibly_and_losses_fall() {
    let dir = fresh_dir("train-all");
    let manifest = manifest_in(&dir.join("a"), shards(), "");
    let out = train(&manifest, false);
    assert!(
        out.status.success(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    let first = metrics(&dir.join("a"));
    assert_eq!(first.len(), 72);
    for stage in ["pwke", "lwvq", "policy"] {
        let lines: Vec<_> = first
            .iter()
            .filter(|l| l["stage"] == stage)
            .cloned()
            .collect();
        let (early, late) = (mean_loss(&lines[..6]), mean_loss(&lines[18..]));
        assert!(
            late < early,
            "{stage}: loss should fall ({early} -> {late})"
        );
    }
    assert!(
        first
            .iter()
            .any(|l| l["terms"].get("region_perplexity").is_some()),
        "LWVQ logs codebook usage"
    );
    for line in &first {
        let norm = line["grad_norm"].as_f64().unwrap_or(f64::NAN);
        assert!(
            norm.is_finite() && norm > 0.0,
            "every step logs its global grad norm: {line}"
        );
    }
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("a/logs/eval.json")).unwrap())
            .unwrap();
    assert_eq!(eval["action_l1_per_dim"].as_array().unwrap().len(), 7);
    assert!(eval["actions_per_s"].as_f64().unwrap() > 0.0);
    assert!(dir.join("a/logs/losses.png").is_file());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("no depth labels") && stderr.contains("no semantics labels"),
        "{stderr}"
    );

    // Same seed → identical metrics.
    let again = manifest_in(&dir.join("b"), shards(), "");
    assert!(train(&again, false).status.success());
    assert_eq!(metrics(&dir.join("b")), first);

    // Existing checkpoints are not overwritten without --resume; with it, a finished run is a no-op.
    let refused = train(&manifest, false);
    assert!(
        !refused.status.success() && text(&refused.stderr).contains("--resume"),
        "{}",
        text(&refused.stderr)
    );
    assert!(train(&manifest, true).status.success());
    assert_eq!(metrics(&dir.join("a")), first);

    let split: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("a/logs/split.json")).unwrap())
            .unwrap();
    assert_eq!(split["held_out"].as_array().unwrap().len(), 1, "{split}");
    assert_eq!(split["stratified_by"], "instruction");
    // An ablation switch changes what is trained.
    let ablated = manifest_in(
        &dir.join("no-depth"),
        shards(),
        "[ablation]\ndepth_cues = false\n",
    );
    assert!(train(&ablated, false).status.success());
    let ablated_metrics = metrics(&dir.join("no-depth"));
    let policy = |m: &[serde_json::Value]| {
        m.iter()
            .filter(|l| l["stage"] == "policy")
            .cloned()
            .collect::<Vec<_>>()
    };
    assert_ne!(
        policy(&ablated_metrics),
        policy(&first),
        "depth_cues = false must change the policy's training"
    );
    // Table VI removes the depth cue rather than zeroing it: LWVQ has no depth terms at all.
    let lwvq = |m: &[serde_json::Value]| -> Vec<serde_json::Value> {
        m.iter().filter(|l| l["stage"] == "lwvq").cloned().collect()
    };
    assert!(lwvq(&first)[0]["terms"]
        .get("depth_reconstruction")
        .is_some());
    assert!(lwvq(&ablated_metrics)
        .iter()
        .all(|l| l["terms"].get("depth_reconstruction").is_none()));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The peak resident set `train` reports at its end.
fn peak_mib(stdout: &str) -> f64 {
    let line = stdout
        .lines()
        .find(|l| l.starts_with("train: peak memory "))
        .unwrap_or_else(|| panic!("no peak memory line: {stdout}"));
    line["train: peak memory ".len()..]
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn loader_memory_does_not_grow_with_the_dataset() {
    // 4 episodes against 40 (ten copies of the sample's shard directory), the same manifest: frames at
    // 128², two steps per phase, a shuffle window of 4 episodes. The old loader held every frame as f32
    // (222 → 1,449 MiB for these two sets); the streaming one holds three windows.
    let dir = fresh_dir("train-memory");
    let copies: Vec<PathBuf> = (0..10)
        .map(|i| {
            // The manifest and the files it lists (paths relative to the directory).
            let copy = dir.join(format!("shards-{i}"));
            let manifest: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(shards().join("shards.json")).unwrap(),
            )
            .unwrap();
            for shard in manifest["shards"].as_array().unwrap() {
                let file = shard["file"].as_str().unwrap();
                std::fs::create_dir_all(copy.join(file).parent().unwrap()).unwrap();
                std::fs::copy(shards().join(file), copy.join(file)).unwrap();
            }
            std::fs::copy(shards().join("shards.json"), copy.join("shards.json")).unwrap();
            copy
        })
        .collect();
    let run = |name: &str, dirs: &[PathBuf]| -> (f64, String) {
        let manifest = manifest_in(&dir.join(name), shards(), "");
        let listed: Vec<String> = dirs
            .iter()
            .map(|d| format!("\"{}\"", d.display()))
            .collect();
        edit_manifest(&manifest, |t| {
            t.replace(
                &format!("shards = [\"{}\"]", shards().display()),
                &format!("shards = [{}]", listed.join(", ")),
            )
            .replace("image_size = 32", "image_size = 128\nshuffle_episodes = 4")
            .replace("_steps = 24", "_steps = 2")
        });
        let out = train(&manifest, false);
        assert!(out.status.success(), "{}", text(&out.stderr));
        let stdout = text(&out.stdout);
        (peak_mib(&stdout), stdout)
    };
    let (small, small_out) = run("small", &[shards().to_path_buf()]);
    let (large, large_out) = run("large", &copies);
    assert!(small_out.contains("train: 4 episodes"), "{small_out}");
    assert!(large_out.contains("train: 40 episodes"), "{large_out}");
    eprintln!("peak resident set: {small:.1} MiB on 4 episodes, {large:.1} MiB on 40");
    assert!(
        large <= 1.3 * small,
        "peak memory grew with the dataset: {small:.1} MiB on 4 episodes, {large:.1} MiB on 40"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_shipped_manifests_parse() {
    for name in [
        "tiny.toml",
        "libero_spatial.toml",
        "paper.toml",
        "paper_openvla.toml",
    ] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("manifests")
            .join(name);
        deltavla_trainer::Manifest::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

/// A short run (4 steps per phase) of the test manifest with `edit` applied to its text; its metrics.
fn short_run(dir: &Path, edit: impl Fn(String) -> String) -> Vec<serde_json::Value> {
    let manifest = manifest_in(dir, shards(), "");
    edit_manifest(&manifest, |t| edit(t.replace("_steps = 24", "_steps = 4")));
    let out = train(&manifest, false);
    assert!(
        out.status.success(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    metrics(dir)
}

fn phase(lines: &[serde_json::Value], name: &str) -> Vec<serde_json::Value> {
    lines
        .iter()
        .filter(|l| l["stage"] == name)
        .cloned()
        .collect()
}

/// `train.accumulation_steps = 2` trains each step on two micro-batches of half the size: the same samples
/// and, up to float rounding, the same loss and update as one batch of the full size.
#[test]
fn gradient_accumulation_trains_the_step_of_the_whole_batch() {
    let dir = fresh_dir("train-accumulation");
    let pwke_only = |t: String| t.replace("seed = 3\n", "seed = 3\nstage = \"pwke\"\n");
    let whole = phase(&short_run(&dir.join("whole"), pwke_only), "pwke");
    let halves = phase(
        &short_run(&dir.join("halves"), |t| {
            pwke_only(t).replace("[train]\n", "[train]\naccumulation_steps = 2\n")
        }),
        "pwke",
    );
    assert_eq!(
        whole.len(),
        halves.len(),
        "one metric line per optimiser step"
    );
    let loss = |l: &serde_json::Value| l["terms"]["loss"].as_f64().unwrap();
    for (step, (a, b)) in whole.iter().zip(&halves).enumerate() {
        let (a, b) = (loss(a), loss(b));
        assert!(
            (a - b).abs() <= 1e-4 * a.abs(),
            "step {step}: loss {b} accumulated over two halves, {a} in one batch"
        );
    }
    assert_ne!(whole, halves, "the accumulated run computed the same bits");
    // An accumulation that does not divide the batch is refused before training.
    let manifest = manifest_in(&dir.join("bad"), shards(), "");
    edit_manifest(&manifest, |t| {
        t.replace("[train]\n", "[train]\naccumulation_steps = 3\n")
    });
    let out = train(&manifest, false);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains(
            "train.accumulation_steps (3) must be positive and divide train.batch_size (8)"
        ),
        "{}",
        text(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn ablation_switches_and_the_state_and_wrist_inputs_change_training() {
    let dir = fresh_dir("train-table-v");
    let base = short_run(&dir.join("base"), |t| t);
    assert!(phase(&base, "policy")[0]["terms"].get("l_var").is_some());
    // w/o CV-Atten: full attention in the policy; PWKE and LWVQ are untouched.
    let full = short_run(&dir.join("full-attention"), |t| {
        format!("{t}\n[ablation]\ncv_atten = false\n")
    });
    assert_eq!(phase(&full, "pwke"), phase(&base, "pwke"));
    assert_ne!(phase(&full, "policy"), phase(&base, "policy"));
    // w/o LWVQ: no LWVQ phase, no variation tokens, no L_var.
    let no_lwvq = short_run(&dir.join("no-lwvq"), |t| {
        format!("{t}\n[ablation]\nlwvq = false\n")
    });
    assert!(phase(&no_lwvq, "lwvq").is_empty());
    let policy = phase(&no_lwvq, "policy");
    assert_eq!(policy.len(), 4);
    assert!(
        policy.iter().all(|l| l["terms"].get("l_var").is_none()),
        "{policy:?}"
    );
    // Table IX, shared variation: one LWVQ unit over every modality, one variation group in the policy.
    let shared = short_run(&dir.join("shared"), |t| {
        format!("{t}\n[ablation]\nseparated_variation = false\n")
    });
    let lwvq = phase(&shared, "lwvq");
    assert!(
        lwvq[0]["terms"].get("shared_reconstruction").is_some(),
        "{:?}",
        lwvq[0]
    );
    assert!(lwvq[0]["terms"].get("depth_reconstruction").is_none());
    assert!(phase(&shared, "policy")[0]["terms"].get("l_var").is_some());
    // The proprioceptive state as one more policy token.
    let with_state = short_run(&dir.join("state"), |t| {
        t.replace(
            "policy_depth = 1",
            "policy_depth = 1\nproprioception = true",
        )
    });
    assert_ne!(phase(&with_state, "policy"), phase(&base, "policy"));
    // The wrist camera as patch tokens.
    let with_wrist = short_run(&dir.join("wrist"), |t| {
        t.replace("policy_depth = 1", "policy_depth = 1\nwrist_camera = true")
    });
    assert_ne!(phase(&with_wrist, "policy"), phase(&base, "policy"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_other_paper_switches_change_training() {
    let dir = fresh_dir("train-tables-vi-x");
    let pwke_only = |t: String| t.replace("seed = 3\n", "seed = 3\nstage = \"pwke\"\n");
    let base_pwke = phase(&short_run(&dir.join("base-pwke"), pwke_only), "pwke");
    // PWKE's switches: Table VII's masked vs bidirectional attention and its region-token count, Table VI's
    // FiLM.
    for (name, edit) in [
        ("bidirectional", "[ablation]\nmasked_attention = false\n"),
        ("no-film", "[ablation]\nfilm = false\n"),
        ("region-16", "[model]\nregion_tokens = 16\n"),
    ] {
        let lines = short_run(&dir.join(name), |t| {
            let t = pwke_only(t);
            match edit.strip_prefix("[model]\n") {
                Some(line) => t.replace("region_tokens = 8\n", line),
                None => format!("{t}\n{edit}"),
            }
        });
        assert_ne!(phase(&lines, "pwke"), base_pwke, "{name} must change PWKE");
    }
    // The policy's: Table VI's semantic cue (its tokens removed), Table IX's continuous and future
    // variation, Table X's variation-token count.
    let base = short_run(&dir.join("base"), |t| t);
    for (name, edit) in [
        ("no-semantics", "[ablation]\nsemantic_cues = false\n"),
        ("continuous", "[ablation]\nvariation = \"continuous\"\n"),
        ("future", "[ablation]\nvariation = \"future\"\n"),
        ("variation-2", "[model]\nvariation_tokens = 2\n"),
    ] {
        let lines = short_run(&dir.join(name), |t| match edit.strip_prefix("[model]\n") {
            Some(line) => t.replace("policy_depth = 1\n", &format!("policy_depth = 1\n{line}")),
            None => format!("{t}\n{edit}"),
        });
        let policy = phase(&lines, "policy");
        assert_ne!(
            policy,
            phase(&base, "policy"),
            "{name} must change the policy"
        );
        let terms = &policy[0]["terms"];
        assert!(terms.get("l_var").is_some(), "{name}: {terms}");
        if name == "future" {
            // "Future" regresses the label maps at t+n (these shards have motion masks only).
            assert!(terms.get("l_var_motion").is_some(), "{terms}");
            assert!(terms.get("l_var_depth").is_none(), "{terms}");
        }
        if name == "no-semantics" {
            let lwvq = phase(&lines, "lwvq");
            assert!(lwvq[0]["terms"].get("semantic_reconstruction").is_none());
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_paper_preset_trains_on_the_embedded_sample() {
    // manifests/paper.toml as shipped (its model, tokens, codebook, n = K = 8, 224² frames), with only the
    // shards, the step counts, the batch, the backend and the output directories changed so that it runs
    // in CI: one step per phase, batch 2, CPU.
    let dir = fresh_dir("train-paper");
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/paper.toml");
    let mut text_of = std::fs::read_to_string(&shipped).unwrap();
    for (from, to) in [
        (
            "shards = [\"../out/libero_spatial\"]".to_string(),
            format!("shards = [\"{}\"]", shards().display()),
        ),
        ("pwke_steps = 60000".into(), "pwke_steps = 1".into()),
        ("lwvq_steps = 30000".into(), "lwvq_steps = 1".into()),
        ("policy_steps = 60000".into(), "policy_steps = 1".into()),
        ("batch_size = 64".into(), "batch_size = 2".into()),
        ("backend = \"wgpu\"".into(), "backend = \"cpu\"".into()),
        (
            "\"../runs/paper/checkpoints\"".into(),
            format!("\"{}\"", dir.join("checkpoints").display()),
        ),
        (
            "\"../runs/paper/logs\"".into(),
            format!("\"{}\"", dir.join("logs").display()),
        ),
    ] {
        assert!(text_of.contains(&from), "paper.toml no longer has {from}");
        text_of = text_of.replace(&from, &to);
    }
    let manifest = dir.join("paper.toml");
    std::fs::write(&manifest, text_of).unwrap();
    let out = train(&manifest, false);
    assert!(
        out.status.success(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    let lines = metrics(&dir);
    assert_eq!(lines.len(), 3, "one step per phase");
    // The paper's n is the chunk: no mismatch warning, and no dead-code reset or EMA terms.
    assert!(
        !text(&out.stderr).contains("data.gap"),
        "{}",
        text(&out.stderr)
    );
    assert!(lines
        .iter()
        .all(|l| !l["terms"].to_string().contains("codes_reset")));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn manifests_and_shards_are_checked_before_training() {
    let dir = fresh_dir("train-checks");
    let shards_copy = dir.join("shards");
    let copied = Command::new("cp")
        .arg("-r")
        .arg(shards())
        .arg(&shards_copy)
        .status()
        .unwrap();
    assert!(copied.success());

    let out = train(
        &manifest_in(
            &dir.join("unknown"),
            &shards_copy,
            "[ablation]\nfilm = true\nfillm = false\n",
        ),
        false,
    );
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("unknown field `fillm`"),
        "{}",
        text(&out.stderr)
    );

    let out = train(
        &manifest_in(&dir.join("missing"), &dir.join("nowhere"), ""),
        false,
    );
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("run `prep run` first"),
        "{}",
        text(&out.stderr)
    );

    let manifest_path = shards_copy.join("shards.json");
    let original = std::fs::read_to_string(&manifest_path).unwrap();
    std::fs::write(
        &manifest_path,
        original.replace("\"schema_version\": 1", "\"schema_version\": 2"),
    )
    .unwrap();
    let out = train(&manifest_in(&dir.join("schema"), &shards_copy, ""), false);
    assert!(
        !out.status.success() && text(&out.stderr).contains("schema version 2"),
        "{}",
        text(&out.stderr)
    );
    std::fs::write(&manifest_path, &original).unwrap();

    let shard = common::first_shard(&shards_copy);
    let mut bytes = std::fs::read(&shard).unwrap();
    let last = bytes.len() - 100;
    bytes[last] ^= 1;
    std::fs::write(&shard, bytes).unwrap();
    let out = train(&manifest_in(&dir.join("tampered"), &shards_copy, ""), false);
    assert!(
        !out.status.success() && text(&out.stderr).contains("SHA-256 does not match"),
        "{}",
        text(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `model.geometry_backbone` puts the frozen DINOv2 of a Depth-Anything V2 checkpoint under the geometry
/// encoder (here the fixtures' reduced model with random test weights): all stages train, the run says which
/// encoder it uses and warns about the test weights, and the result differs from the linear patch embedding;
/// an image size that is not a multiple of 14 is refused before training.
#[test]
fn a_dinov2_backbone_from_a_depth_anything_checkpoint_drives_the_geometry_encoder() {
    let weights = common::tiny_weights_dir("train-backbone", None);
    let dir = fresh_dir("train-backbone");
    let with_backbone = |sub: &str, image_size: usize, backbone: bool| {
        let path = manifest_in(&dir.join(sub), shards(), "");
        edit_manifest(&path, |text| {
            let text = text
                .replace("image_size = 32", &format!("image_size = {image_size}"))
                .replace("patch = 8", "patch = 7")
                .replace("pwke_steps = 24", "pwke_steps = 6")
                .replace("lwvq_steps = 24", "lwvq_steps = 6")
                .replace("policy_steps = 24", "policy_steps = 6");
            if backbone {
                text.replace(
                    "[model]\n",
                    &format!("[model]\ngeometry_backbone = \"{}\"\n", weights.display()),
                )
            } else {
                text
            }
        });
        path
    };
    let out = train(&with_backbone("dino", 28, true), false);
    let stderr = text(&out.stderr);
    assert!(out.status.success(), "{}{stderr}", text(&out.stdout));
    assert!(stderr.contains("frozen DINOv2"), "{stderr}");
    assert!(stderr.contains("RANDOM TEST WEIGHTS"), "{stderr}");
    let dino = metrics(&dir.join("dino"));
    assert_eq!(dino.len(), 18);
    assert!(dino
        .iter()
        .all(|l| l["terms"]["loss"].as_f64().unwrap().is_finite()));

    let out = train(&with_backbone("plain", 28, false), false);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let plain = metrics(&dir.join("plain"));
    let pwke = |lines: &[serde_json::Value]| -> Vec<f64> {
        lines
            .iter()
            .filter(|l| l["stage"] == "pwke")
            .map(|l| l["terms"]["loss"].as_f64().unwrap())
            .collect()
    };
    assert_ne!(pwke(&dino), pwke(&plain), "the backbone changed nothing");

    let out = train(&with_backbone("bad-size", 35, true), false);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("multiple of 14"),
        "{}",
        text(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&weights);
}

/// Trains every stage for 3 steps on Burn's wgpu backend (llvmpipe in CI), `model_extra` appended to the
/// manifest's [model] table; returns the metrics lines.
fn train_on_wgpu(name: &str, model_extra: &str) -> (PathBuf, Vec<serde_json::Value>) {
    let dir = fresh_dir(name);
    let path = manifest_in(&dir, shards(), "");
    edit_manifest(&path, |t| {
        t.replace(
            "policy_depth = 1\n",
            &format!("policy_depth = 1\n{model_extra}"),
        )
        .replace("seed = 3\n", "seed = 3\nbackend = \"wgpu\"\n")
        .replace("pwke_steps = 24", "pwke_steps = 3")
        .replace("lwvq_steps = 24", "lwvq_steps = 3")
        .replace("policy_steps = 24", "policy_steps = 3")
    });
    let out = train_command(&path, false)
        .env("BURN_DEVICE", "wgpu")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    let lines = metrics(&dir);
    (dir, lines)
}

/// `train.backend = "wgpu"`: every stage trains on Burn's wgpu backend (llvmpipe in CI), with finite losses,
/// and the eval runs there too.
#[test]
fn training_runs_on_the_wgpu_backend() {
    let (dir, lines) = train_on_wgpu("train-wgpu", "");
    assert_eq!(lines.len(), 9);
    for line in &lines {
        let loss = line["terms"]["loss"].as_f64().unwrap_or(f64::NAN);
        assert!(loss.is_finite(), "{line}");
        assert!(
            line["grad_norm"].as_f64().unwrap_or(f64::NAN).is_finite(),
            "{line}"
        );
    }
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("logs/eval.json")).unwrap())
            .unwrap();
    assert_eq!(eval["action_l1_per_dim"].as_array().unwrap().len(), 7);
}

/// The fused kernels on wgpu (our WGSL attention and VQ ops, the hand-written attention backward) against
/// the plain-Burn formulation (`model.fused_kernels = false`: dense bias, autodiff-derived backward) on the
/// same device: every logged loss of a short run on the tiny shards agrees within 5e-6 (relative), and so
/// do the gradient norms — the two paths differ only by f32 rounding.
#[test]
fn fused_kernels_on_wgpu_match_the_plain_burn_path() {
    let (_, fused) = train_on_wgpu("train-fused", "fused_kernels = true\n");
    let (_, plain) = train_on_wgpu("train-plain-burn", "fused_kernels = false\n");
    assert_eq!(fused.len(), 9);
    assert_eq!(fused.len(), plain.len());
    // Relative difference, with a floor so that terms near zero compare absolutely.
    let relative = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-3);
    let mut worst = (0.0f64, String::new());
    for (f, p) in fused.iter().zip(&plain) {
        let terms = p["terms"].as_object().unwrap();
        assert!(!terms.is_empty());
        let mut pairs: Vec<(String, f64, f64)> = terms
            .iter()
            .map(|(name, expected)| {
                (
                    name.clone(),
                    f["terms"][name].as_f64().unwrap_or(f64::NAN),
                    expected.as_f64().unwrap_or(f64::NAN),
                )
            })
            .collect();
        pairs.push((
            "grad_norm".into(),
            f["grad_norm"].as_f64().unwrap_or(f64::NAN),
            p["grad_norm"].as_f64().unwrap_or(f64::NAN),
        ));
        for (name, a, b) in pairs {
            let d = relative(a, b);
            assert!(d.is_finite(), "{name}: fused {a} vs plain {b}");
            if d > worst.0 {
                worst = (
                    d,
                    format!("{name} at step {}: fused {a} vs plain {b}", p["step"]),
                );
            }
        }
    }
    eprintln!(
        "fused vs plain: largest relative difference {:.2e} ({})",
        worst.0, worst.1
    );
    // Measured on lavapipe: 4.8e-7 at most (f32 rounding of the two op orders); 10x margin.
    assert!(
        worst.0 <= 5e-6,
        "fused and plain differ by {:.2e}: {}",
        worst.0,
        worst.1
    );
}

/// `train.codebook_ema_decay`: the codebook follows the running means of its assignments (no codebook
/// loss in the objective), so the quantisation error it logs falls over the LWVQ stage; a decay outside
/// (0, 1) is a manifest error naming the key.
#[test]
fn ema_codebook_updates_pull_codes_towards_their_assignments() {
    let dir = fresh_dir("train-ema");
    let path = manifest_in(&dir, shards(), "");
    edit_manifest(&path, |t| {
        t.replace(
            "seed = 3\n",
            "seed = 3\ncodebook_ema_decay = 0.8\ncodebook_reset_every = 0\n",
        )
        .replace("policy_steps = 24", "policy_steps = 1")
    });
    let out = train(&path, false);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines: Vec<_> = metrics(&dir)
        .into_iter()
        .filter(|l| l["stage"] == "lwvq")
        .collect();
    let error = |l: &serde_json::Value| {
        ["region", "semantic", "depth"]
            .iter()
            .map(|m| l["terms"][format!("{m}_codebook")].as_f64().unwrap())
            .sum::<f64>()
    };
    let (first, last) = (error(&lines[0]), error(&lines[lines.len() - 1]));
    assert!(
        last.is_finite() && last < 0.5 * first,
        "codebook error {first} → {last}"
    );

    edit_manifest(&path, |t| {
        t.replace("codebook_ema_decay = 0.8", "codebook_ema_decay = 1.5")
    });
    let out = train(&path, false);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("codebook_ema_decay"),
        "{}",
        text(&out.stderr)
    );
}

/// Shards with depth and semantic columns (made with the fixtures' random test weights): the PWKE depth and
/// semantic decoders train on them (their L_cur terms are logged and fall over the stage), and `train` warns
/// that the columns are not labels.
#[test]
fn depth_and_semantic_columns_train_their_pwke_decoders() {
    let weights = common::tiny_weights_dir("train-labels", None);
    common::add_tiny_sam_weights(&weights, "vit");
    let dir = fresh_dir("train-labels");
    let shards_dir = labelled_shards(&dir, &weights, &[]);
    let path = manifest_in(&dir.join("run"), &shards_dir, "");
    edit_manifest(&path, |t| {
        t.replace("lwvq_steps = 24", "lwvq_steps = 2")
            .replace("policy_steps = 24", "policy_steps = 2")
    });
    let out = train(&path, false);
    let stderr = text(&out.stderr);
    assert!(out.status.success(), "{}{stderr}", text(&out.stdout));
    for column in ["depth", "semantics"] {
        assert!(
            stderr.contains(&format!(
                "shard column '{column}' was made with RANDOM TEST WEIGHTS"
            )),
            "no warning for {column}:\n{stderr}"
        );
    }
    let lines: Vec<_> = metrics(&dir.join("run"))
        .into_iter()
        .filter(|l| l["stage"] == "pwke")
        .collect();
    assert_eq!(lines.len(), 24);
    for term in ["l_cur_motion", "l_cur_depth", "l_cur_semantics"] {
        let values: Vec<f64> = lines
            .iter()
            .map(|l| l["terms"][term].as_f64().unwrap_or(f64::NAN))
            .collect();
        assert!(
            values.iter().all(|v| v.is_finite()),
            "{term} missing or not finite: {values:?}"
        );
        let (early, late) = (
            values[..6].iter().sum::<f64>(),
            values[18..].iter().sum::<f64>(),
        );
        assert!(late < early, "{term} should fall: {early} -> {late}");
    }
    // L_cur is the weighted sum of its terms: with the depth term weighted 0 and semantics 0.5, the
    // first step's loss is motion + semantics / 2 (same seed, same first batch).
    let weighted = manifest_in(
        &dir.join("weighted"),
        &shards_dir,
        "\n[train.l_cur_weights]\ndepth = 0.0\nsemantics = 0.5\n",
    );
    edit_manifest(&weighted, |t| t.replace("_steps = 24", "_steps = 1"));
    let out = train(&weighted, false);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let first = &metrics(&dir.join("weighted"))[0];
    let term = |name: &str| first["terms"][name].as_f64().unwrap();
    let expected = term("l_cur_motion") + 0.5 * term("l_cur_semantics");
    assert!(
        (term("loss") - expected).abs() <= 1e-5 * expected.abs().max(1.0),
        "loss {} is not motion + semantics / 2 = {expected}: {first}",
        term("loss")
    );
    assert_eq!(
        term("l_cur_depth"),
        lines[0]["terms"]["l_cur_depth"].as_f64().unwrap()
    );
    // Table VIII: label noise reaches the depth and semantic targets too (same seed, same batch).
    let noisy = manifest_in(
        &dir.join("noisy"),
        &shards_dir,
        "\n[ablation]\nprior_noise = 0.3\n",
    );
    edit_manifest(&noisy, |t| t.replace("_steps = 24", "_steps = 1"));
    assert!(train(&noisy, false).status.success());
    let noisy_first = &metrics(&dir.join("noisy"))[0];
    for name in ["l_cur_motion", "l_cur_depth", "l_cur_semantics"] {
        assert_ne!(
            noisy_first["terms"][name], lines[0]["terms"][name],
            "{name} must see the label noise"
        );
    }
    // Table IX "future": the policy's variation tokens regress every label map at t+n.
    let future = manifest_in(
        &dir.join("future"),
        &shards_dir,
        "\n[ablation]\nvariation = \"future\"\n",
    );
    edit_manifest(&future, |t| t.replace("_steps = 24", "_steps = 1"));
    let out = train(&future, false);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let policy = metrics(&dir.join("future"))
        .into_iter()
        .find(|l| l["stage"] == "policy")
        .unwrap();
    for term in ["l_var_motion", "l_var_depth", "l_var_semantics"] {
        let value = policy["terms"][term].as_f64().unwrap_or(f64::NAN);
        assert!(value.is_finite() && value > 0.0, "{term}: {policy}");
    }
    let _ = std::fs::remove_dir_all(&weights);
}

/// The LWVQ dead-code reset (`train.codebook_reset_every`) keeps more codes in use than no reset, on the same
/// seed and data.
#[test]
fn dead_code_reset_keeps_more_codes_in_use() {
    let dir = fresh_dir("train-reset");
    let codes_used = |sub: &str, every: usize| -> f64 {
        let path = manifest_in(&dir.join(sub), shards(), "");
        edit_manifest(&path, |t| {
            t.replace(
                "seed = 3\n",
                &format!("seed = 3\ncodebook_reset_every = {every}\n"),
            )
            .replace("policy_steps = 24", "policy_steps = 1")
        });
        let out = train(&path, false);
        assert!(out.status.success(), "{}", text(&out.stderr));
        let lines: Vec<_> = metrics(&dir.join(sub))
            .into_iter()
            .filter(|l| l["stage"] == "lwvq")
            .collect();
        if every == 0 {
            assert!(lines
                .iter()
                .all(|l| l["terms"].get("region_codes_reset").is_none()));
        } else {
            assert!(lines
                .iter()
                .any(|l| l["terms"].get("region_codes_reset").is_some()));
        }
        let late = &lines[lines.len() - 8..];
        late.iter()
            .map(|l| {
                ["region", "semantic", "depth"]
                    .iter()
                    .map(|m| l["terms"][format!("{m}_codes_used")].as_f64().unwrap())
                    .sum::<f64>()
            })
            .sum::<f64>()
            / late.len() as f64
    };
    let (without, with) = (codes_used("off", 0), codes_used("on", 5));
    assert!(
        with > without,
        "codes used with reset {with} vs without {without}"
    );
}

/// Motion columns from a tracker with random test weights (the fixtures' reduced CoTracker3) make `train`
/// warn, as depth and semantics columns do.
#[test]
fn motion_columns_from_random_test_tracker_weights_make_train_warn() {
    let dir = fresh_dir("train-cotracker");
    let weights = dir.join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    common::add_tiny_cotracker_weights(&weights);
    let shards_dir = labelled_shards(&dir, &weights, &["--motion-grid-step", "16"]);
    let path = manifest_in(&dir.join("run"), &shards_dir, "");
    edit_manifest(&path, |t| {
        t.replace("pwke_steps = 24", "pwke_steps = 2")
            .replace("lwvq_steps = 24", "lwvq_steps = 2")
            .replace("policy_steps = 24", "policy_steps = 2")
    });
    let out = train(&path, false);
    let stderr = text(&out.stderr);
    assert!(out.status.success(), "{}{stderr}", text(&out.stdout));
    for column in ["motion.mask", "motion.displacement", "motion.visible"] {
        assert!(
            stderr.contains(&format!(
                "shard column '{column}' was made with RANDOM TEST WEIGHTS"
            )),
            "no warning for {column}:\n{stderr}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The ids Hugging Face's Python `tokenizers` gives each line of `texts` with `tokenizer` (trained first as
/// a small BPE tokenizer with `train_bpe`).
fn reference_ids(python: &str, texts: &Path, tokenizer: &Path, train_bpe: bool) -> Vec<Vec<u32>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/tokenizers_reference.py");
    let mut command = Command::new(python);
    command.arg(&script).arg(texts).arg(tokenizer);
    if train_bpe {
        command.arg("--train-bpe");
    }
    let out = command.output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn instructions_are_tokenized_whole_by_the_shipped_or_a_given_tokenizer() {
    use deltavla_trainer::tokenizer::InstructionTokenizer;
    let Some(python) = common::python_with(&["tokenizers"]) else {
        return;
    };
    let dir = fresh_dir("train-tokenizer");
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("trainer/assets");
    // The shipped file is what its script builds (the vocabulary is listed, so the bytes are stable).
    let rebuilt = dir.join("rebuilt");
    std::fs::create_dir_all(&rebuilt).unwrap();
    for file in ["build_tokenizer.py", "libero_instructions.txt"] {
        std::fs::copy(assets.join(file), rebuilt.join(file)).unwrap();
    }
    let built = Command::new(python)
        .arg("build_tokenizer.py")
        .current_dir(&rebuilt)
        .output()
        .unwrap();
    assert!(built.status.success(), "{}", text(&built.stderr));
    assert_eq!(
        std::fs::read(rebuilt.join("libero_tokenizer.json")).unwrap(),
        std::fs::read(assets.join("libero_tokenizer.json")).unwrap(),
        "trainer/assets/libero_tokenizer.json is not what build_tokenizer.py makes"
    );
    // Our encoding is the reference library's, for LIBERO's instructions and for text outside them, with
    // the shipped tokenizer and with another model (BPE) written by the reference library.
    let texts = dir.join("texts.txt");
    let mut lines = std::fs::read_to_string(assets.join("libero_instructions.txt")).unwrap();
    lines.push_str("Put the zebra-striped MUG in the dishwasher, twice!\nopen the 3rd drawer\n");
    std::fs::write(&texts, &lines).unwrap();
    let bpe = dir.join("bpe");
    std::fs::create_dir_all(&bpe).unwrap();
    for (file, train_bpe) in [
        (assets.join("libero_tokenizer.json"), false),
        (bpe.join("tokenizer.json"), true),
    ] {
        let expected = reference_ids(python, &texts, &file, train_bpe);
        let ours = InstructionTokenizer::load(Some(&file), 64).unwrap();
        for (line, ids) in lines.lines().zip(&expected) {
            let rows = ours.encode(line).unwrap();
            let got: Vec<u32> = rows.iter().map(|r| r - 1).collect();
            assert_eq!(&got, ids, "{}: {line:?}", file.display());
        }
    }
    // Training with the BPE tokenizer by directory: the run keeps a copy of it.
    let pretrained = manifest_in(&dir.join("bpe-run"), shards(), "");
    edit_manifest(&pretrained, |t| {
        t.replace(
            "[model]\n",
            &format!("[model]\ntokenizer = \"{}\"\n", bpe.display()),
        )
        .replace("_steps = 24", "_steps = 1")
        .replace("seed = 3\n", "seed = 3\nstage = \"pwke\"\n")
    });
    let out = train(&pretrained, false);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(
        std::fs::read(dir.join("bpe-run/logs/tokenizer.json")).unwrap(),
        std::fs::read(bpe.join("tokenizer.json")).unwrap()
    );
    // The next phase under another tokenizer (the shipped one) would map ids to the wrong rows: refused.
    edit_manifest(&pretrained, |t| {
        t.replace(&format!("tokenizer = \"{}\"\n", bpe.display()), "")
            .replace("stage = \"pwke\"", "stage = \"lwvq\"")
    });
    let refused = train(&pretrained, true);
    assert!(!refused.status.success());
    assert!(
        text(&refused.stderr).contains("another tokenizer"),
        "{}",
        text(&refused.stderr)
    );
    // Too few tokens for an instruction: an error naming the episode, before any training.
    let short = manifest_in(&dir.join("short"), shards(), "");
    edit_manifest(&short, |t| {
        t.replace("[model]\n", "[model]\ninstruction_tokens = 3\n")
    });
    let out = train(&short, false);
    let stderr = text(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("episode ") && stderr.contains("more than model.instruction_tokens = 3"),
        "{stderr}"
    );
    assert!(
        !dir.join("short/checkpoints").exists(),
        "nothing was trained"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_training_run_stops_quietly_when_its_reader_goes() {
    let dir = fresh_dir("train-closed-stdout");
    let manifest = manifest_in(&dir, shards(), "");
    edit_manifest(&manifest, |m| m.replace("_steps = 24", "_steps = 2"));
    common::assert_quiet_on_closed_stdout(train_command(&manifest, false), "train --manifest");
    assert!(
        dir.join("logs").join("eval.json").is_file(),
        "the run itself went on to the end"
    );
}

/// Starts `train --manifest manifest` (whose run directory is `run`) and returns it, still running, once
/// `stage` has a checkpoint at `step` or later and has not finished.
fn train_until_checkpoint(
    manifest: &Path,
    run: &Path,
    stage: &str,
    step: u64,
    point: &str,
) -> std::process::Child {
    let mut child = train_command(manifest, false)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    while !latest_checkpoint(&run.join("checkpoints"), stage)
        .is_some_and(|(s, finished, _)| s >= step && !finished)
    {
        assert!(
            child.try_wait().unwrap().is_none(),
            "{point}: train ended before the kill point"
        );
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "{point}: never reached"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    child
}

/// Starts a training run in `run` and SIGKILLs it once `stage` has a checkpoint at `step` or later and has not
/// finished, `delay_ms` after that (to land between two checkpoints); returns its manifest and the step of
/// the checkpoint it left. A machine fast enough to finish the phase within the delay gets the run again
/// with half the delay (the last try has none): what is tested is a kill inside the phase, not a time.
fn kill_inside_phase(
    run: &Path,
    stage: &str,
    step: u64,
    delay_ms: u64,
    point: &str,
) -> (PathBuf, u64) {
    let mut delay = delay_ms;
    loop {
        let _ = std::fs::remove_dir_all(run);
        let manifest = manifest_in(run, shards(), "");
        let mut child = train_until_checkpoint(&manifest, run, stage, step, point);
        std::thread::sleep(Duration::from_millis(delay));
        let still_running = child.try_wait().unwrap().is_none();
        child.kill().unwrap(); // SIGKILL
        let _ = child.wait();
        let (kept, finished, _) = latest_checkpoint(&run.join("checkpoints"), stage).unwrap();
        if still_running && !finished && kept >= step {
            return (manifest, kept);
        }
        assert!(
            delay > 0,
            "{point}: killed right at the kill point, the phase must still be running"
        );
        delay /= 2;
    }
}

#[test]
fn killed_training_resumes_to_the_same_checkpoints_metrics_and_eval() {
    let dir = fresh_dir("train-kill");
    let reference = dir.join("reference");
    assert!(train(&manifest_in(&reference, shards(), ""), false)
        .status
        .success());
    let (metrics_ref, checkpoints_ref, eval_ref) = (
        metrics(&reference),
        final_checkpoints(&reference),
        eval_without_timing(&reference),
    );
    // Ten kill points over the three phases: once a phase has a checkpoint at `step` or later but has not
    // finished, plus a delay that lands between two checkpoints.
    let points: [(&str, u64, u64); 10] = [
        ("pwke", 8, 0),
        ("pwke", 8, 60),
        ("pwke", 16, 0),
        ("lwvq", 8, 0),
        ("lwvq", 8, 60),
        ("lwvq", 16, 0),
        ("policy", 8, 0),
        ("policy", 8, 60),
        ("policy", 16, 0),
        ("policy", 16, 60),
    ];
    for (k, (stage, step, delay_ms)) in points.into_iter().enumerate() {
        let run = dir.join(format!("killed-{k}"));
        let point = format!("{stage} after step {step} (+{delay_ms} ms)");
        let (manifest, kept) = kill_inside_phase(&run, stage, step, delay_ms, &point);
        if k == 0 {
            // The position only means something under the shuffle window it was written with.
            let changed = run.join("other-window.toml");
            std::fs::copy(&manifest, &changed).unwrap();
            edit_manifest(&changed, |t| {
                t.replace(
                    "eval_episodes = 1\n",
                    "eval_episodes = 1\nshuffle_episodes = 3\n",
                )
            });
            let refused = train(&changed, true);
            assert!(
                !refused.status.success(),
                "a changed shuffle window must not resume"
            );
            assert!(
                text(&refused.stderr).contains("shuffle_episodes"),
                "{}",
                text(&refused.stderr)
            );
        }
        let resumed = train(&manifest, true);
        let said = text(&resumed.stderr);
        assert!(resumed.status.success(), "{point}: {said}");
        assert!(
            said.contains(&format!("resuming stage {stage} at step {kept}")),
            "{point}: the run must resume {stage} from step {kept}: {said}"
        );
        assert_eq!(metrics(&run), metrics_ref, "{point}: metrics");
        assert!(
            final_checkpoints(&run) == checkpoints_ref,
            "{point}: final checkpoints differ"
        );
        assert_eq!(eval_without_timing(&run), eval_ref, "{point}: eval.json");
        let _ = std::fs::remove_dir_all(&run);
    }
    // --resume with nothing to resume is an error, not a silent fresh start; --resume-or-start starts.
    let fresh = dir.join("fresh");
    let manifest = manifest_in(&fresh, shards(), "");
    edit_manifest(&manifest, |m| m.replace("_steps = 24", "_steps = 2"));
    let refused = train(&manifest, true);
    assert!(
        !refused.status.success() && text(&refused.stderr).contains("--resume-or-start"),
        "{}",
        text(&refused.stderr)
    );
    assert!(!fresh.join("checkpoints").exists(), "nothing was trained");
    let started = train_command(&manifest, false)
        .arg("--resume-or-start")
        .output()
        .unwrap();
    assert!(started.status.success(), "{}", text(&started.stderr));
    assert!(fresh.join("logs/eval.json").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The reduced OpenVLA fixture as a weights directory: its weights as `model.safetensors` and a
/// `deltavla-openvla.json` written from the manifest's description of the reduced model.
fn openvla_weights_dir(name: &str) -> (PathBuf, usize) {
    const OPENVLA_WEIGHTS: Consumer = Consumer {
        fixture: "openvla_tiny",
        files: &["weights"],
        tensors: &[],
    };
    let fixture = Manifest::load().fixture(&OPENVLA_WEIGHTS);
    let dir = fresh_dir(name);
    std::fs::copy(fixture.file("weights"), dir.join("model.safetensors")).unwrap();
    let cfg = fixture.config();
    let vit = |section: &str| {
        let s = &cfg[section];
        serde_json::json!({
            "timm_id": s["timm_id"], "img_size": s["img_size"],
            "dim": s["overrides"]["embed_dim"], "depth": s["overrides"]["depth"],
            "heads": s["overrides"]["num_heads"],
        })
    };
    let description = serde_json::json!({
        "featurizer": vit("featurizer"),
        "fused_featurizer": vit("fused_featurizer"),
        "text_config": cfg["text_config"],
        "random_test_weights": true,
    });
    std::fs::write(dir.join("deltavla-openvla.json"), description.to_string()).unwrap();
    // A checkpoint's tokenizer.json, small enough for the reduced LM's vocabulary (the policy embeds the
    // instruction with the LM's own embedding), trained by Hugging Face tokenizers on LIBERO-like phrases.
    let python = common::python_with(&["tokenizers"]).expect("python3 with tokenizers");
    let texts = dir.join("texts.txt");
    std::fs::write(
        &texts,
        "In: What action should the robot take to move the red block to the left of the table?\nOut:\n\
         put the yellow bowl on the right plate\npick up the black bowl and place it in the basket\n\
         open the top drawer\n",
    )
    .unwrap();
    let made = Command::new(python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/tokenizers_reference.py"))
        .arg(&texts)
        .arg(dir.join("tokenizer.json"))
        .arg("--train-bpe")
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", text(&made.stderr));
    let size = as_usize(&cfg["featurizer"]["img_size"], "img_size");
    (dir, size)
}

/// The `[model]` header with the OpenVLA backbone on `weights` (small LoRA, room for OpenVLA's prompt).
fn openvla_model_section(weights: &Path) -> String {
    format!(
        "[model]\nbackbone = \"openvla\"\nweights = \"{}\"\nlora_rank = 4\nlora_alpha = 8.0\ninstruction_tokens = 64\n",
        weights.display()
    )
}

#[test]
fn openvla_featurizers_drive_pwke_and_its_language_model_the_policy() {
    let (weights, size) = openvla_weights_dir("train-openvla-weights");
    let dir = fresh_dir("train-openvla");
    let with_openvla = |sub: &str, image_size: usize, openvla: bool| {
        let path = manifest_in(&dir.join(sub), shards(), "");
        edit_manifest(&path, |text| {
            let text = text
                .replace("image_size = 32", &format!("image_size = {image_size}"))
                .replace("pwke_steps = 24", "pwke_steps = 12")
                .replace("lwvq_steps = 24", "lwvq_steps = 4")
                .replace("policy_steps = 24", "policy_steps = 4");
            if openvla {
                text.replace("[model]\n", &openvla_model_section(&weights))
            } else {
                text
            }
        });
        path
    };
    let out = train(&with_openvla("openvla", size, true), false);
    let stderr = text(&out.stderr);
    assert!(out.status.success(), "{}{stderr}", text(&out.stdout));
    assert!(
        stderr.contains("OpenVLA's pretrained featurizers"),
        "{stderr}"
    );
    assert!(stderr.contains("RANDOM TEST WEIGHTS"), "{stderr}");
    // `model.weights_dtype = "auto"` on the CPU keeps f32.
    assert!(
        stderr.contains("the featurizers' frozen weights are stored as F32"),
        "{stderr}"
    );
    assert!(
        stderr.contains("policy on OpenVLA's language model"),
        "{stderr}"
    );
    // The checkpoint's own tokenizer reads the instructions, inside OpenVLA's prompt.
    assert!(
        stderr.contains("instructions in OpenVLA's prompt")
            && stderr.contains("train-openvla-weights/tokenizer.json"),
        "{stderr}"
    );
    let lines = metrics(&dir.join("openvla"));
    assert_eq!(lines.len(), 20, "every step of the three stages is logged");
    assert!(lines
        .iter()
        .all(|l| l["terms"]["loss"].as_f64().unwrap().is_finite()));
    let pwke: Vec<f64> = (lines.iter())
        .filter(|l| l["stage"] == "pwke")
        .map(|l| l["terms"]["loss"].as_f64().unwrap())
        .collect();
    let (first, last) = (&pwke[..4], &pwke[pwke.len() - 4..]);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        mean(last) < mean(first),
        "PWKE's loss does not fall: {pwke:?}"
    );
    // With Burn's gradient checkpointing (activations recomputed in the backward pass) the run is the same:
    // every metric and every checkpoint byte.
    let recomputed = with_openvla("recomputed", size, true);
    edit_manifest(&recomputed, |text| {
        text.replace("[train]\n", "[train]\ngradient_checkpointing = true\n")
    });
    let out = train(&recomputed, false);
    let said = text(&out.stderr);
    assert!(out.status.success(), "{said}");
    assert!(said.contains("gradient checkpointing on"), "{said}");
    assert_eq!(
        metrics(&dir.join("recomputed")),
        lines,
        "metrics with gradient checkpointing"
    );
    assert!(
        final_checkpoints(&dir.join("recomputed")) == final_checkpoints(&dir.join("openvla")),
        "checkpoints with gradient checkpointing differ"
    );
    // The frozen weights stored as f16 train the same phases to nearby numbers (not the same: the
    // products with the frozen weights run in f16).
    let halved = with_openvla("f16", size, true);
    edit_manifest(&halved, |text| {
        text.replace("[model]\n", "[model]\nweights_dtype = \"f16\"\n")
    });
    let out = train(&halved, false);
    let said = text(&out.stderr);
    assert!(out.status.success(), "{said}");
    assert!(
        said.contains("the featurizers' frozen weights are stored as F16")
            && said.contains("the language model's frozen weights are stored as F16"),
        "{said}"
    );
    assert!(!said.contains("frozen weights are stored as F32"), "{said}");
    let f16_lines = metrics(&dir.join("f16"));
    assert_eq!(f16_lines.len(), lines.len());
    let first_loss = |lines: &[serde_json::Value], stage: &str| {
        (lines.iter())
            .find(|l| l["stage"] == stage)
            .map(|l| l["terms"]["loss"].as_f64().unwrap())
            .unwrap()
    };
    for stage in ["pwke", "policy"] {
        let (a, b) = (first_loss(&f16_lines, stage), first_loss(&lines, stage));
        assert!(
            (a - b).abs() <= 0.01 * b.abs() && a != b,
            "{stage}: first loss {a} with f16 weights, {b} with f32"
        );
    }
    // The same manifest without the backbone trains other numbers.
    let out = train(&with_openvla("scratch", size, false), false);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let scratch: Vec<f64> = (metrics(&dir.join("scratch")).iter())
        .filter(|l| l["stage"] == "pwke")
        .map(|l| l["terms"]["loss"].as_f64().unwrap())
        .collect();
    assert_ne!(pwke, scratch, "the OpenVLA encoders changed nothing");
    let policy = |lines: &[serde_json::Value]| -> Vec<f64> {
        (lines.iter())
            .filter(|l| l["stage"] == "policy")
            .map(|l| l["terms"]["loss"].as_f64().unwrap())
            .collect()
    };
    assert_ne!(
        policy(&lines),
        policy(&metrics(&dir.join("scratch"))),
        "the policy on the LM trains as the from-scratch one"
    );
    // A picture size the checkpoint was not made for is refused before training.
    let out = train(&with_openvla("bad-size", size / 2, true), false);
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains(&format!("data.image_size = {size}")),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&weights);
}

/// ΔVLA on the OpenVLA fixture killed inside the policy phase (the LM under CV-Atten, LoRA) resumes to
/// the metrics and final checkpoints of an uninterrupted run.
#[test]
fn openvla_training_killed_in_the_policy_phase_resumes_bit_identically() {
    let (weights, size) = openvla_weights_dir("train-openvla-kill-weights");
    let dir = fresh_dir("train-openvla-kill");
    let manifest_for = |sub: &str| {
        let path = manifest_in(&dir.join(sub), shards(), "");
        edit_manifest(&path, |text| {
            text.replace("image_size = 32", &format!("image_size = {size}"))
                .replace("pwke_steps = 24", "pwke_steps = 4")
                .replace("lwvq_steps = 24", "lwvq_steps = 4")
                .replace("policy_steps = 24", "policy_steps = 16")
                .replace("checkpoint_every = 8", "checkpoint_every = 4")
                .replace("[model]\n", &openvla_model_section(&weights))
        });
        path
    };
    let reference = dir.join("reference");
    let out = train(&manifest_for("reference"), false);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let run = dir.join("killed");
    let manifest = manifest_for("killed");
    let mut child = train_until_checkpoint(&manifest, &run, "policy", 8, "policy after step 8");
    child.kill().unwrap(); // SIGKILL
    let _ = child.wait();
    let (kept, finished, _) = latest_checkpoint(&run.join("checkpoints"), "policy").unwrap();
    assert!(!finished && kept >= 8, "killed inside the policy phase");
    // The checkpoints hold only what trains over the pretrained base: LoRA adapters and ΔVLA's modules
    // (FFN-W, a trainable copy of a pretrained MLP, among them), no frozen base weight of an adapted layer.
    for stage in ["pwke", "policy"] {
        let (_, _, dir) = latest_checkpoint(&run.join("checkpoints"), stage).unwrap();
        let pack = burn_pack::Reader::from_file(dir.join("model.bpk")).unwrap();
        let names = pack.tensor_names();
        assert!(
            names.iter().any(|n| n.ends_with("adapter.a_t"))
                && names.iter().any(|n| n.ends_with("adapter.b_t")),
            "{stage}: no LoRA adapter in {names:?}"
        );
        let frozen: Vec<&&str> = names
            .iter()
            .filter(|n| n.ends_with("base.weight_t") || n.ends_with("base.bias"))
            .filter(|n| !n.contains(".world_ffn."))
            .collect();
        assert!(
            frozen.is_empty(),
            "{stage} checkpoint holds frozen base tensors {frozen:?}"
        );
    }
    // Resuming over other pretrained weights (one byte of the checkpoint changed) is refused, as those
    // adapters were trained for another base; nothing is written.
    let other = dir.join("other-weights");
    std::fs::create_dir_all(&other).unwrap();
    for entry in std::fs::read_dir(&weights).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), other.join(entry.file_name())).unwrap();
    }
    let mut bytes = std::fs::read(other.join("model.safetensors")).unwrap();
    *bytes.last_mut().unwrap() ^= 0x01;
    std::fs::write(other.join("model.safetensors"), bytes).unwrap();
    let original = std::fs::read_to_string(&manifest).unwrap();
    edit_manifest(&manifest, |text| {
        text.replace(
            &format!("weights = \"{}\"", weights.display()),
            &format!("weights = \"{}\"", other.display()),
        )
    });
    assert_ne!(std::fs::read_to_string(&manifest).unwrap(), original);
    let refused = train(&manifest, true);
    let said = text(&refused.stderr);
    assert!(!refused.status.success(), "{said}");
    assert!(said.contains("other pretrained weights"), "{said}");
    assert_eq!(
        latest_checkpoint(&run.join("checkpoints"), "policy").map(|(s, f, _)| (s, f)),
        Some((kept, false))
    );
    std::fs::write(&manifest, original).unwrap();
    let resumed = train(&manifest, true);
    let said = text(&resumed.stderr);
    assert!(resumed.status.success(), "{said}");
    assert!(
        said.contains(&format!("resuming stage policy at step {kept}")),
        "{said}"
    );
    assert_eq!(metrics(&run), metrics(&reference), "metrics");
    assert!(
        final_checkpoints(&run) == final_checkpoints(&reference),
        "final checkpoints differ"
    );
    // `train serve`'s policy rebuilds the OpenVLA model from run.json and acts, the same chunk each time.
    use deltavla_trainer::{CheckpointChoice, Frame, FrameOrientation, Observation, Policy};
    let policy = Policy::load(
        &run.join("logs"),
        CheckpointChoice::Latest,
        FrameOrientation::Upright,
        None,
    )
    .unwrap();
    let observation = Observation {
        image: Frame {
            height: 40,
            width: 48,
            rgb: (0..40 * 48 * 3).map(|i| (i * 7 % 251) as u8).collect(),
        },
        wrist_image: None,
        state: None,
        prompt: "put the bowl on the plate".into(),
    };
    let first = policy.act(&observation).unwrap();
    assert!(first.values.iter().all(|v| v.is_finite()));
    assert_eq!(policy.act(&observation).unwrap(), first);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&weights);
}
