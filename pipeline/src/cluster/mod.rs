//! Scale-out on an existing scheduler: `prep plan` seals the work ([`sealed`]), `prep run --plan P
//! --worker i/N` computes slice i of N (shards s with s mod N = i) and commits a create-only completion
//! record per shard ([`record`]), `prep status` says what is done, running or missing, and `prep merge`
//! checks every record and shard and writes `shards.json` and the data card. A worker skips shards whose
//! record and file are intact, and resumes a preempted shard from the per-episode cache; the shard bytes
//! depend only on the plan, so any split into workers merges to the same output.
//!
//! The output may be an object-store prefix (`--out s3://…`): workers compute in a local staging
//! directory, upload each shard by multipart upload (invisible until complete) before creating its record,
//! and the merge re-hashes every shard object as it streams and writes the manifest and card there.

pub mod local_gpu;
pub mod record;
pub mod sealed;

use std::path::Path;
use std::sync::Arc;

use deltavla_core::schema::MANIFEST_FILE;
use deltavla_core::{ShardManifest, SCHEMA_VERSION};
use serde_json::json;

use crate::error::{PipelineError, Result};
use crate::run::planned::{run_shards, scan};
use crate::run::{remove_unlisted, write_card, RunOptions, SummaryTotals};
use record::{CompletionRecord, Heartbeat};
pub use sealed::{PlanBody, SealedPlan, PLAN_FILE};

/// Which slice of the shards a worker computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WorkerSlot {
    pub index: usize,
    pub count: usize,
}

impl WorkerSlot {
    /// `i/N`, with 0 ≤ i < N.
    pub fn parse(text: &str) -> std::result::Result<WorkerSlot, String> {
        let parsed = text
            .split_once('/')
            .and_then(|(i, n)| Some((i.trim().parse().ok()?, n.trim().parse().ok()?)));
        match parsed {
            Some((index, count)) if index < count => Ok(WorkerSlot { index, count }),
            _ => Err(format!(
                "--worker takes i/N with 0 <= i < N (e.g. 0/4), not `{text}`"
            )),
        }
    }

    /// The slot a scheduler gives: Slurm's `SLURM_ARRAY_TASK_ID` / `SLURM_ARRAY_TASK_COUNT`, or a
    /// Kubernetes Indexed Job's `JOB_COMPLETION_INDEX` with the count from `--workers`
    /// (`SLURM_ARRAY_TASK_COUNT` wins when both give one).
    pub fn from_environment(
        workers: Option<usize>,
    ) -> std::result::Result<Option<WorkerSlot>, String> {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
        let index = var("SLURM_ARRAY_TASK_ID").or_else(|| var("JOB_COMPLETION_INDEX"));
        let Some(index) = index else {
            return Ok(None);
        };
        let count = var("SLURM_ARRAY_TASK_COUNT")
            .and_then(|c| c.parse().ok())
            .or(workers)
            .ok_or_else(|| {
                "the worker index comes from the environment but the worker count does not: pass --workers N".to_string()
            })?;
        WorkerSlot::parse(&format!("{index}/{count}")).map(Some)
    }

    pub fn name(&self) -> String {
        format!("{}/{}", self.index, self.count)
    }

    /// The shards of this slice, of `total`.
    pub fn shards(&self, total: usize) -> Vec<usize> {
        (0..total)
            .filter(|s| s % self.count == self.index)
            .collect()
    }
}

/// `prep plan`: scans the sources once and seals the plan into the output directory (and into `remote`,
/// when the output is in object storage; `options.out` is then its staging directory). Episode files of
/// a mirrored source are recorded by their URL under `source_url`.
pub fn seal(
    options: &RunOptions,
    args: Vec<String>,
    remote: Option<Arc<crate::storage::Remote>>,
    source_url: Option<&str>,
) -> Result<SealedPlan> {
    std::fs::create_dir_all(&options.out).map_err(|e| PipelineError::io(&options.out, e))?;
    let mut scanned = scan(options)?;
    if let (Some(url), Some(dir)) = (source_url, &options.source) {
        let dir = dir.display().to_string();
        for episode in &mut scanned.episodes {
            if let Some(rel) = episode.path.strip_prefix(&dir) {
                episode.path = format!(
                    "{}/{}",
                    url.trim_end_matches('/'),
                    rel.trim_start_matches('/')
                );
            }
        }
    }
    let shards = sealed::balance(&scanned.episodes, options.episodes_per_shard);
    SealedPlan::write(
        &options.out,
        PlanBody {
            version: 1,
            prep: format!("deltavla prep {}", env!("CARGO_PKG_VERSION")),
            args,
            episodes: scanned.episodes,
            stages: scanned.stages,
            shards,
        },
        remote,
    )
}

/// What a worker did.
#[derive(Debug, Clone, Default)]
pub struct SliceReport {
    pub shards: usize,
    pub computed: usize,
    /// Already complete (record and file intact).
    pub skipped: usize,
    /// Computed here, but another worker committed the record first (same bytes).
    pub raced: usize,
}

/// Computes `slot`'s shards of `plan` with `options` (the plan's own, with this machine's jobs and device).
pub fn run_slice(plan: &SealedPlan, options: &RunOptions, slot: WorkerSlot) -> Result<SliceReport> {
    let mine = slot.shards(plan.body.shards.len());
    let mut report = SliceReport {
        shards: mine.len(),
        ..SliceReport::default()
    };
    let mut todo = Vec::new();
    for &s in &mine {
        match record::read(plan, s)? {
            Some(done) if record::shard_intact(plan, &done)? => report.skipped += 1,
            _ => todo.push(plan.shard_to_run(s)),
        }
    }
    if todo.is_empty() {
        return Ok(report);
    }
    let worker = slot.name();
    let host = record::host_name();
    let started = record::now_unix();
    let mut heartbeat = Heartbeat {
        worker: worker.clone(),
        host: host.clone(),
        pid: std::process::id(),
        started_unix: started,
        updated_unix: started,
        shards_done: report.skipped,
        shards_total: mine.len(),
    };
    record::beat(plan, &heartbeat)?;
    let result = run_shards(
        options,
        &plan.body.episodes,
        &plan.body.stages,
        &todo,
        |outcome| {
            let stored = publish(plan, &outcome.entry.file, &outcome.totals.thumbnails)?;
            let committed = record::commit(
                plan,
                &CompletionRecord {
                    plan_sha256: plan.sha256.clone(),
                    shard: outcome.shard,
                    device: outcome.card.engine.clone(),
                    entry: outcome.entry,
                    totals: outcome.totals,
                    quarantined: outcome.quarantined,
                    card: outcome.card,
                    worker: worker.clone(),
                    host: host.clone(),
                    throughput: outcome.throughput,
                    stored,
                },
            )?;
            match committed {
                record::Committed::Now => report.computed += 1,
                record::Committed::Before => report.raced += 1,
            }
            heartbeat.shards_done += 1;
            heartbeat.updated_unix = record::now_unix();
            record::beat(plan, &heartbeat)
        },
    );
    record::end_heartbeat(plan, &worker);
    result.map(|()| report)
}

/// For a plan in object storage: uploads a computed shard (multipart) and its thumbnails from the
/// staging directory, before its record is created.
fn publish(
    plan: &SealedPlan,
    file: &str,
    thumbnails: &[String],
) -> Result<Option<crate::storage::StoredObject>> {
    let Some(remote) = &plan.remote else {
        return Ok(None);
    };
    let stored = remote.upload(file, &plan.out.join(file))?;
    for thumbnail in thumbnails {
        let path = plan.out.join(thumbnail);
        let bytes = std::fs::read(&path).map_err(|e| PipelineError::io(&path, e))?;
        remote.put(thumbnail, &bytes)?;
    }
    Ok(Some(stored))
}

/// One shard's state.
#[derive(Debug, Clone, PartialEq)]
pub enum ShardState {
    Done {
        worker: String,
        host: String,
    },
    /// A record exists but the shard file is missing or changed.
    Damaged,
    Missing,
}

/// A running worker, from its heartbeat.
#[derive(Debug, Clone)]
pub struct WorkerState {
    pub heartbeat: Heartbeat,
    /// No heartbeat for longer than the limit, or its process is gone from this host.
    pub stale: bool,
}

pub struct Status {
    pub shards: Vec<(String, ShardState)>,
    pub workers: Vec<WorkerState>,
}

impl Status {
    pub fn all_done(&self) -> bool {
        self.shards
            .iter()
            .all(|(_, s)| matches!(s, ShardState::Done { .. }))
    }
}

/// `prep status`: every shard's state and every worker's heartbeat.
pub fn status(plan: &SealedPlan, stale_after_s: u64) -> Result<Status> {
    let mut shards = Vec::new();
    for (s, shard) in plan.body.shards.iter().enumerate() {
        let state = match record::read(plan, s)? {
            Some(r) if record::shard_intact(plan, &r)? => ShardState::Done {
                worker: r.worker,
                host: r.host,
            },
            Some(_) => ShardState::Damaged,
            None => ShardState::Missing,
        };
        shards.push((shard.file.clone(), state));
    }
    let here = record::host_name();
    let now = record::now_unix();
    let workers = record::heartbeats(plan)?
        .into_iter()
        .map(|heartbeat| {
            let gone =
                heartbeat.host == here && !Path::new(&format!("/proc/{}", heartbeat.pid)).exists();
            let silent = now.saturating_sub(heartbeat.updated_unix) > stale_after_s;
            WorkerState {
                stale: gone || silent,
                heartbeat,
            }
        })
        .collect();
    Ok(Status { shards, workers })
}

/// A shard's bytes against its entry: the file re-hashed, or the object re-hashed as it streams.
fn check_shard(plan: &SealedPlan, entry: &deltavla_core::ShardEntry) -> Result<()> {
    let problem = match &plan.remote {
        Some(remote) => match remote.sha256(&entry.file)? {
            None => Some("no such object".to_string()),
            Some(sha) if sha != entry.sha256 => Some(format!("its SHA-256 is {sha}")),
            Some(_) => None,
        },
        None => ShardManifest::check(&plan.out, entry)
            .err()
            .map(|p| p.to_string()),
    };
    match problem {
        None => Ok(()),
        Some(problem) => Err(PipelineError::input(
            record::location(plan, &entry.file),
            None,
            format!("not the bytes its completion record lists ({problem}); rerun its worker"),
        )),
    }
}

/// What the merge wrote.
pub struct MergeReport {
    pub shards: usize,
    pub episodes: usize,
    pub frames: usize,
    pub workers: Vec<String>,
}

/// `prep merge`: every shard's record and bytes checked, then `shards.json` and the data card.
pub fn merge(plan: &SealedPlan) -> Result<MergeReport> {
    let out = &plan.out;
    let mut records = Vec::with_capacity(plan.body.shards.len());
    let mut missing = Vec::new();
    for (s, shard) in plan.body.shards.iter().enumerate() {
        match record::read(plan, s)? {
            Some(r) => {
                if r.entry.file != shard.file
                    || !r.entry.episodes.iter().all(|e| shard.episodes.contains(e))
                {
                    return Err(PipelineError::input(
                        record::record_path(plan, s),
                        None,
                        format!("the record does not describe the plan's {}", shard.file),
                    ));
                }
                check_shard(plan, &r.entry)?;
                records.push(r);
            }
            None => missing.push(shard.file.clone()),
        }
    }
    if !missing.is_empty() {
        return Err(PipelineError::Other(format!(
            "{} of {} shards have no completion record yet: {} (`prep status --plan` lists their slices)",
            missing.len(),
            plan.body.shards.len(),
            missing.join(", ")
        )));
    }
    let first = records
        .first()
        .ok_or_else(|| PipelineError::Other("the plan has no shards".into()))?;
    let mut parts = first.card.clone();
    let mut engines: Vec<String> = Vec::new();
    for r in &records {
        let mut same = r.card.clone();
        same.engine.clone_from(&parts.engine);
        if same != parts {
            return Err(PipelineError::input(
                record::record_path(plan, r.shard),
                None,
                format!(
                    "its shard was made with other columns or stages than {}",
                    first.entry.file
                ),
            ));
        }
        if !engines.contains(&r.card.engine) {
            engines.push(r.card.engine.clone());
        }
    }
    parts.engine = engines.join("; ");
    let mut totals = SummaryTotals::default();
    let mut quarantined = Vec::new();
    for r in &records {
        totals.absorb(&r.totals);
        quarantined.extend(r.quarantined.iter().cloned());
    }
    let keep_thumbnail = |name: &str| totals.thumbnails.iter().any(|t| t == name);
    let keep_shard = |name: &str| plan.body.shards.iter().any(|s| s.file == name);
    match &plan.remote {
        Some(remote) => {
            remote.remove_unlisted("thumbnails", ".png", keep_thumbnail)?;
            remote.remove_unlisted("shards", ".parquet", keep_shard)?;
        }
        None => {
            remove_unlisted(out, "thumbnails", ".png", keep_thumbnail)?;
            remove_unlisted(out, "shards", ".parquet", keep_shard)?;
        }
    }
    let manifest = ShardManifest {
        schema_version: SCHEMA_VERSION,
        shards: records.iter().map(|r| r.entry.clone()).collect(),
    };
    manifest.store(out)?;
    let mut workers: Vec<String> = records.iter().map(|r| r.worker.clone()).collect();
    workers.sort();
    workers.dedup();
    let slices: Vec<serde_json::Value> = records
        .iter()
        .map(|r| json!({"shard": r.entry.file, "worker": r.worker, "host": r.host, "device": r.device}))
        .collect();
    let throughput = json!({
        "note": "a planned run: each worker's own timings, from the last shard it committed",
        "workers": workers.len(),
        "slices": slices,
        "per_worker": workers.iter().map(|w| {
            let last = records.iter().rev().find(|r| &r.worker == w).map(|r| r.throughput.clone());
            (w.clone(), last.unwrap_or(serde_json::Value::Null))
        }).collect::<serde_json::Map<_, _>>(),
    });
    let plan_json = json!({
        "sha256": plan.sha256,
        "shards": plan.body.shards.len(),
        "episodes": plan.body.episodes.len(),
    });
    write_card(
        out,
        &parts,
        &totals,
        &manifest,
        quarantined,
        Some(plan_json),
        throughput,
    )?;
    if let Some(remote) = &plan.remote {
        // The manifest last: a reader that finds it finds the card and every shard it lists.
        for name in [
            crate::card::CARD_JSON,
            crate::card::CARD_MARKDOWN,
            MANIFEST_FILE,
        ] {
            let path = out.join(name);
            let bytes = std::fs::read(&path).map_err(|e| PipelineError::io(&path, e))?;
            remote.put(name, &bytes)?;
        }
    }
    Ok(MergeReport {
        shards: records.len(),
        episodes: totals.episodes,
        frames: totals.frames,
        workers,
    })
}
