//! What a worker leaves behind: a completion record per shard (create-only: written to a temporary file,
//! then hard-linked to its name, which fails if another worker got there first) and a heartbeat file
//! while it runs. Both live in `<out>/.plan-<hash>/`, so records of another plan never count.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use deltavla_core::ShardEntry;
use serde::{Deserialize, Serialize};

use super::sealed::SealedPlan;
use crate::atomic::write_atomic;
use crate::card::Quarantined;
use crate::error::{PipelineError, Result};
use crate::run::{CardParts, SummaryTotals};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompletionRecord {
    pub plan_sha256: String,
    pub shard: usize,
    pub entry: ShardEntry,
    pub totals: SummaryTotals,
    pub quarantined: Vec<Quarantined>,
    pub card: CardParts,
    /// `i/N`, the host and the device the shard was computed on.
    pub worker: String,
    pub host: String,
    pub device: String,
    pub throughput: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    pub worker: String,
    pub host: String,
    pub pid: u32,
    pub started_unix: u64,
    pub updated_unix: u64,
    pub shards_done: usize,
    pub shards_total: usize,
}

pub fn now_unix() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown-host".into())
}

fn plan_dir(plan: &SealedPlan) -> PathBuf {
    plan.out.join(format!(".plan-{}", plan.short()))
}

pub fn record_path(plan: &SealedPlan, shard: usize) -> PathBuf {
    plan_dir(plan)
        .join("done")
        .join(format!("shard-{shard:05}.json"))
}

pub fn heartbeat_dir(plan: &SealedPlan) -> PathBuf {
    plan_dir(plan).join("running")
}

pub fn heartbeat_path(plan: &SealedPlan, worker: &str) -> PathBuf {
    heartbeat_dir(plan).join(format!("worker-{}.json", worker.replace('/', "-of-")))
}

/// Whether this call committed the record, or another worker had already.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Committed {
    Now,
    Before,
}

/// Commits `record` create-only.
pub fn commit(plan: &SealedPlan, record: &CompletionRecord) -> Result<Committed> {
    let path = record_path(plan, record.shard);
    let dir = path.parent().unwrap_or(&plan.out).to_path_buf();
    std::fs::create_dir_all(&dir).map_err(|e| PipelineError::io(&dir, e))?;
    let text =
        serde_json::to_string_pretty(record).map_err(|e| PipelineError::Other(e.to_string()))?;
    let staged = dir.join(format!(
        ".shard-{:05}.{}.{}.tmp",
        record.shard,
        std::process::id(),
        now_unix()
    ));
    write_atomic(&staged, format!("{text}\n").as_bytes())?;
    let linked = std::fs::hard_link(&staged, &path);
    let _ = std::fs::remove_file(&staged);
    match linked {
        Ok(()) => Ok(Committed::Now),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(Committed::Before),
        Err(e) => Err(PipelineError::io(&path, e)),
    }
}

/// The record of shard `shard`, if one was committed; a record that does not parse, or names another
/// plan or shard, is an error naming its file.
pub fn read(plan: &SealedPlan, shard: usize) -> Result<Option<CompletionRecord>> {
    let path = record_path(plan, shard);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(PipelineError::io(&path, e)),
    };
    let record: CompletionRecord = serde_json::from_str(&text).map_err(|e| {
        PipelineError::input(&path, None, format!("corrupt completion record: {e}"))
    })?;
    if record.plan_sha256 != plan.sha256 || record.shard != shard {
        return Err(PipelineError::input(
            &path,
            None,
            "this completion record belongs to another plan or shard",
        ));
    }
    Ok(Some(record))
}

pub fn beat(plan: &SealedPlan, heartbeat: &Heartbeat) -> Result<()> {
    let path = heartbeat_path(plan, &heartbeat.worker);
    let dir = heartbeat_dir(plan);
    std::fs::create_dir_all(&dir).map_err(|e| PipelineError::io(&dir, e))?;
    let text = serde_json::to_string(heartbeat).map_err(|e| PipelineError::Other(e.to_string()))?;
    write_atomic(&path, text.as_bytes())
}

pub fn heartbeats(plan: &SealedPlan) -> Vec<Heartbeat> {
    let mut beats: Vec<Heartbeat> = std::fs::read_dir(heartbeat_dir(plan))
        .map(|entries| {
            entries
                .flatten()
                .filter(|e| e.file_name().to_string_lossy().ends_with(".json"))
                .filter_map(|e| std::fs::read_to_string(e.path()).ok())
                .filter_map(|t| serde_json::from_str(&t).ok())
                .collect()
        })
        .unwrap_or_default();
    beats.sort_by(|a: &Heartbeat, b| a.worker.cmp(&b.worker));
    beats
}

pub fn end_heartbeat(plan: &SealedPlan, worker: &str) {
    let _ = std::fs::remove_file(heartbeat_path(plan, worker));
}

/// Whether the file a record names still has the recorded bytes.
pub fn shard_intact(out: &Path, record: &CompletionRecord) -> bool {
    deltavla_core::ShardManifest::check(out, &record.entry).is_ok()
}
