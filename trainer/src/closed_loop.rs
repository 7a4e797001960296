//! Closed-loop evaluation during training (`eval.closed_loop_every`): the policy of a checkpointed step is
//! served on a loopback port by the same server as `train serve`, `eval.script` (eval/libero_eval.py)
//! drives the LIBERO simulator against it, its `success.json` is summarised into
//! `<log_dir>/closed_loop.jsonl`, and the step with the highest success rate so far is copied to
//! `<checkpoint_dir>/policy/best` (ties keep the earlier step).

use std::path::Path;
use std::process::Command;
use std::sync::{Arc, Mutex};

use serde_json::{json, Value};

use crate::checkpoint;
use crate::context::Context;
use crate::error::{Result, TrainError};
use crate::model::policy::Policy as PolicyNetwork;
use crate::model::pwke::Pwke;
use crate::phase::PhaseKind;
use crate::run_record::RunRecord;
use crate::serve::{server, Policy};

/// Serves step `step`'s policy (checkpointed at `dir`) to the evaluation script and keeps it as the best
/// checkpoint when it beats the previous best. Returns the step's success rate.
pub(crate) fn evaluate_step(
    context: &Context,
    pwke: &Pwke,
    network: &PolicyNetwork,
    step: usize,
    dir: &Path,
) -> Result<f64> {
    let eval = &context.manifest.eval;
    let log_dir = &context.manifest.output.log_dir;
    let script = eval.script.as_ref().ok_or_else(|| {
        TrainError::shards(log_dir, "eval.closed_loop_every is set without eval.script")
    })?;
    let (_, record) = RunRecord::locate(log_dir)?;
    let policy = Policy::from_parts(
        context.spec.for_inference(),
        pwke.clone(),
        network.clone(),
        record,
        dir.to_path_buf(),
        step,
    );
    let handle = server::start(Arc::new(Mutex::new(policy)), "127.0.0.1:0")?;
    let out = log_dir.join("closed_loop").join(format!("step-{step:08}"));
    let mut command = Command::new(&eval.python);
    command
        .arg(script)
        .args(["--host", "127.0.0.1", "--port"])
        .arg(handle.address().port().to_string())
        .arg("--suites")
        .arg(eval.suites.join(","))
        .arg("--trials")
        .arg(eval.trials.to_string())
        .arg("--out")
        .arg(&out);
    if let Some(tasks) = &eval.tasks {
        let list: Vec<String> = tasks.iter().map(usize::to_string).collect();
        command.arg("--tasks").arg(list.join(","));
    }
    if let Some(steps) = eval.max_steps {
        command.arg("--max-steps").arg(steps.to_string());
    }
    command.args(&eval.args);
    tracing::info!("closed-loop evaluation of policy step {step}: {command:?}");
    let output = command
        .output()
        .map_err(|e| TrainError::io(&eval.python, e))?;
    handle.stop();
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let tail: Vec<&str> = stderr.lines().rev().take(12).collect();
        return Err(TrainError::shards(
            script,
            format!(
                "closed-loop evaluation of step {step} failed ({}):\n{}",
                output.status,
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            ),
        ));
    }
    let success_path = out.join("success.json");
    let text =
        std::fs::read_to_string(&success_path).map_err(|e| TrainError::io(&success_path, e))?;
    let success: Value = serde_json::from_str(&text)
        .map_err(|e| TrainError::shards(&success_path, format!("not JSON: {e}")))?;
    let rate = success["success_rate"].as_f64().ok_or_else(|| {
        TrainError::shards(&success_path, "no success_rate in the evaluation's output")
    })?;
    let line = json!({
        "step": step,
        "success_rate": rate,
        "suites": success["suites"].as_object().map(|suites| suites
            .iter()
            .map(|(name, s)| (name.clone(), s["success_rate"].clone()))
            .collect::<serde_json::Map<_, _>>()),
        "success_json": success_path.display().to_string(),
    });
    append_line(&log_dir.join("closed_loop.jsonl"), &line)?;
    let root = context.checkpoints();
    let stage = PhaseKind::Policy.name();
    let previous = std::fs::read_to_string(checkpoint::best_dir(&root, stage).join("best.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .and_then(|v| v["success_rate"].as_f64());
    match previous {
        Some(best) if rate <= best => {
            tracing::info!(
                "closed loop: step {step} succeeds in {:.1} % of trials (the best stays at {:.1} %)",
                100.0 * rate,
                100.0 * best
            );
        }
        _ => {
            checkpoint::keep_best(&root, stage, dir, &line)?;
            tracing::info!(
                "closed loop: step {step} succeeds in {:.1} % of trials, kept as the best checkpoint",
                100.0 * rate
            );
        }
    }
    Ok(rate)
}

fn append_line(path: &Path, line: &Value) -> Result<()> {
    use std::io::Write;
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))?;
    writeln!(file, "{line}").map_err(|e| TrainError::io(path, e))?;
    file.sync_all().map_err(|e| TrainError::io(path, e))
}
