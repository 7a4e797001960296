//! What a worker leaves behind: a completion record per shard (create-only: written to a temporary file,
//! then hard-linked to its name, which fails if another worker got there first) and a heartbeat file
//! while it runs. Both live in `<out>/.plan-<hash>/`, so records of another plan never count. For a
//! plan in object storage they are objects under the same names: the record created with S3's
//! `If-None-Match: *` (one of two racing workers gets a refusal), the heartbeat overwritten whole.

use std::path::PathBuf;
use std::time::{SystemTime, UNIX_EPOCH};

use deltavla_core::ShardEntry;
use serde::{Deserialize, Serialize};

use super::sealed::SealedPlan;
use crate::atomic::write_atomic;
use crate::card::Quarantined;
use crate::error::{PipelineError, Result};
use crate::run::{CardParts, SummaryTotals};
use crate::storage::StoredObject;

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
    /// For a plan in object storage: the shard object the worker uploaded (a later overwrite has another
    /// entity tag).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stored: Option<StoredObject>,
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

/// Where the plan's records and heartbeats live, relative to the output.
fn plan_dir(plan: &SealedPlan) -> String {
    format!(".plan-{}", plan.short())
}

fn record_name(plan: &SealedPlan, shard: usize) -> String {
    format!("{}/done/shard-{shard:05}.json", plan_dir(plan))
}

fn heartbeat_dir(plan: &SealedPlan) -> String {
    format!("{}/running", plan_dir(plan))
}

fn heartbeat_name(plan: &SealedPlan, worker: &str) -> String {
    format!(
        "{}/worker-{}.json",
        heartbeat_dir(plan),
        worker.replace('/', "-of-")
    )
}

/// Where `rel` is: a path in the output directory, or the object's URL.
pub fn location(plan: &SealedPlan, rel: &str) -> PathBuf {
    match &plan.remote {
        Some(remote) => PathBuf::from(remote.url_of(rel)),
        None => plan.out.join(rel),
    }
}

pub fn record_path(plan: &SealedPlan, shard: usize) -> PathBuf {
    location(plan, &record_name(plan, shard))
}

/// Whether this call committed the record, or another worker had already.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Committed {
    Now,
    Before,
}

/// Commits `record` create-only.
pub fn commit(plan: &SealedPlan, record: &CompletionRecord) -> Result<Committed> {
    let text =
        serde_json::to_string_pretty(record).map_err(|e| PipelineError::Other(e.to_string()))?;
    if let Some(remote) = &plan.remote {
        let created = remote.create(
            &record_name(plan, record.shard),
            format!("{text}\n").as_bytes(),
        )?;
        return Ok(if created {
            Committed::Now
        } else {
            Committed::Before
        });
    }
    let path = record_path(plan, record.shard);
    let dir = path.parent().unwrap_or(&plan.out).to_path_buf();
    std::fs::create_dir_all(&dir).map_err(|e| PipelineError::io(&dir, e))?;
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
    let text = match &plan.remote {
        Some(remote) => match remote.get(&record_name(plan, shard))? {
            Some(bytes) => String::from_utf8_lossy(&bytes).into_owned(),
            None => return Ok(None),
        },
        None => match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(PipelineError::io(&path, e)),
        },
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
    let name = heartbeat_name(plan, &heartbeat.worker);
    let text = serde_json::to_string(heartbeat).map_err(|e| PipelineError::Other(e.to_string()))?;
    if let Some(remote) = &plan.remote {
        return remote.put(&name, text.as_bytes()).map(|_| ());
    }
    let dir = plan.out.join(heartbeat_dir(plan));
    std::fs::create_dir_all(&dir).map_err(|e| PipelineError::io(&dir, e))?;
    write_atomic(&plan.out.join(name), text.as_bytes())
}

/// Every worker's last heartbeat; one that cannot be read is left out (a worker mid-write, or gone).
pub fn heartbeats(plan: &SealedPlan) -> Result<Vec<Heartbeat>> {
    let texts: Vec<Vec<u8>> = match &plan.remote {
        Some(remote) => {
            let mut texts = Vec::new();
            for (name, _) in remote.list(&heartbeat_dir(plan))? {
                if name.ends_with(".json") {
                    texts.extend(remote.get(&name)?);
                }
            }
            texts
        }
        None => std::fs::read_dir(plan.out.join(heartbeat_dir(plan)))
            .map(|entries| {
                entries
                    .flatten()
                    .filter(|e| e.file_name().to_string_lossy().ends_with(".json"))
                    .filter_map(|e| std::fs::read(e.path()).ok())
                    .collect()
            })
            .unwrap_or_default(),
    };
    let mut beats: Vec<Heartbeat> = texts
        .iter()
        .filter_map(|t| serde_json::from_slice(t).ok())
        .collect();
    beats.sort_by(|a: &Heartbeat, b| a.worker.cmp(&b.worker));
    Ok(beats)
}

pub fn end_heartbeat(plan: &SealedPlan, worker: &str) {
    let name = heartbeat_name(plan, worker);
    match &plan.remote {
        Some(remote) => {
            if let Err(e) = remote.delete(&name) {
                tracing::warn!("the heartbeat stays behind: {e}");
            }
        }
        None => {
            let _ = std::fs::remove_file(plan.out.join(name));
        }
    }
}

/// Whether the shard a record names still has the recorded bytes: re-hashed in a local output; in
/// object storage, the object the worker uploaded (same size and entity tag) is still there.
pub fn shard_intact(plan: &SealedPlan, record: &CompletionRecord) -> Result<bool> {
    match &plan.remote {
        Some(remote) => Ok(record.stored.is_some()
            && remote.head(&record.entry.file)?.as_ref() == record.stored.as_ref()),
        None => Ok(deltavla_core::ShardManifest::check(&plan.out, &record.entry).is_ok()),
    }
}
