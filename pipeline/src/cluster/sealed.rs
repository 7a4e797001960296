//! The sealed plan, `<out>/plan.json`: the `prep run` options as a canonical argument list, every episode
//! (key, file, content hash, frames), the stage set (versions, parameters, weights and their SHA-256), and
//! the shards, balanced by frame count. The file holds the plan and the SHA-256 of its canonical JSON;
//! a plan whose hash does not match its content is refused, and every completion record names the hash.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::error::{PipelineError, Result};
use crate::plan::{shard_count, shard_file};
use crate::run::planned::{ScannedEpisode, ShardToRun};
use crate::storage::{is_remote, staging_dir, Remote};

pub const PLAN_FILE: &str = "plan.json";
const PLAN_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannedShard {
    pub file: String,
    /// Episode indices, ascending.
    pub episodes: Vec<u32>,
    pub frames: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanBody {
    pub version: u32,
    /// The `prep` that sealed it.
    pub prep: String,
    /// `prep run` arguments that fix the output (paths absolute; no --out, --jobs, --device).
    pub args: Vec<String>,
    pub episodes: Vec<ScannedEpisode>,
    pub stages: serde_json::Value,
    pub shards: Vec<PlannedShard>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanFile {
    sha256: String,
    plan: PlanBody,
}

/// A plan read back and checked, with the directory it sits in (the output directory).
#[derive(Debug, Clone)]
pub struct SealedPlan {
    pub sha256: String,
    pub body: PlanBody,
    /// The output directory; for a plan in object storage, the local staging directory the workers
    /// compute in before they upload.
    pub out: PathBuf,
    /// The object-store prefix the plan sits in, when it does: shards, records, heartbeats, the
    /// manifest and the card go there.
    pub remote: Option<Arc<Remote>>,
}

fn digest(body: &PlanBody) -> Result<String> {
    let bytes = serde_json::to_vec(body).map_err(|e| PipelineError::Other(e.to_string()))?;
    Ok(deltavla_core::hashing::sha256_hex(&bytes))
}

/// Shards of about `per_shard` episodes, balanced by frames: episodes longest first (ties by index)
/// each go to the shard with the fewest frames so far (ties: the lowest shard).
pub fn balance(episodes: &[ScannedEpisode], per_shard: usize) -> Vec<PlannedShard> {
    let count = shard_count(episodes.len(), per_shard);
    let mut order: Vec<&ScannedEpisode> = episodes.iter().collect();
    order.sort_by(|a, b| b.frames.cmp(&a.frames).then(a.index.cmp(&b.index)));
    let mut shards: Vec<PlannedShard> = (0..count)
        .map(|s| PlannedShard {
            file: shard_file(s, count),
            episodes: Vec::new(),
            frames: 0,
        })
        .collect();
    for episode in order {
        let lightest = (0..count)
            .min_by_key(|&s| (shards[s].frames, shards[s].episodes.len(), s))
            .unwrap_or(0);
        shards[lightest].episodes.push(episode.index);
        shards[lightest].frames += episode.frames;
    }
    for shard in &mut shards {
        shard.episodes.sort_unstable();
    }
    shards.retain(|s| !s.episodes.is_empty());
    shards
}

impl SealedPlan {
    /// Seals `body` into `out/plan.json` (atomically), and into the object store when there is one.
    pub fn write(out: &Path, body: PlanBody, remote: Option<Arc<Remote>>) -> Result<SealedPlan> {
        let sha256 = digest(&body)?;
        let file = PlanFile {
            sha256: sha256.clone(),
            plan: body,
        };
        let text =
            serde_json::to_string_pretty(&file).map_err(|e| PipelineError::Other(e.to_string()))?;
        let bytes = format!("{text}\n");
        write_atomic(&out.join(PLAN_FILE), bytes.as_bytes())?;
        if let Some(remote) = &remote {
            remote.put(PLAN_FILE, bytes.as_bytes())?;
        }
        Ok(SealedPlan {
            sha256,
            body: file.plan,
            out: out.to_path_buf(),
            remote,
        })
    }

    /// Reads and checks the plan at `location`: a local path, or the URL of a `plan.json` in object
    /// storage (whose prefix is then the output, staged locally under [`staging_dir`]).
    pub fn open(location: &str) -> Result<SealedPlan> {
        if !is_remote(location) {
            return SealedPlan::load(Path::new(location));
        }
        let (prefix, name) = location
            .trim_end_matches('/')
            .rsplit_once('/')
            .filter(|(prefix, _)| !prefix.ends_with(':') && !prefix.ends_with(":/"))
            .ok_or_else(|| PipelineError::Storage {
                url: location.into(),
                reason: "name the plan object itself (…/plan.json)".into(),
            })?;
        let remote = Remote::open(prefix)?;
        let bytes = remote.get(name)?.ok_or_else(|| PipelineError::Storage {
            url: location.into(),
            reason: "no plan here (`prep plan --out` with this prefix makes one)".into(),
        })?;
        let text = String::from_utf8(bytes).map_err(|_| PipelineError::Storage {
            url: location.into(),
            reason: "not a plan: not UTF-8 text".into(),
        })?;
        let out = staging_dir(prefix)?;
        std::fs::create_dir_all(&out).map_err(|e| PipelineError::io(&out, e))?;
        let mut plan = SealedPlan::parse(&text, Path::new(location), out)?;
        plan.remote = Some(Arc::new(remote));
        Ok(plan)
    }

    /// Reads and checks a plan: its hash must be its content's.
    pub fn load(path: &Path) -> Result<SealedPlan> {
        let text = std::fs::read_to_string(path).map_err(|e| PipelineError::io(path, e))?;
        let out = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        SealedPlan::parse(&text, path, out)
    }

    fn parse(text: &str, path: &Path, out: PathBuf) -> Result<SealedPlan> {
        let file: PlanFile = serde_json::from_str(text)
            .map_err(|e| PipelineError::input(path, None, format!("not a plan: {e}")))?;
        if file.plan.version != PLAN_VERSION {
            return Err(PipelineError::input(
                path,
                None,
                format!(
                    "plan version {} (this prep reads version {PLAN_VERSION})",
                    file.plan.version
                ),
            ));
        }
        let actual = digest(&file.plan)?;
        if actual != file.sha256 {
            return Err(PipelineError::input(
                path,
                None,
                format!(
                    "the plan's content hashes to {}…, not the {}… it was sealed with: it was edited after `prep plan`; make a new plan",
                    &actual[..12],
                    &file.sha256[..file.sha256.len().min(12)]
                ),
            ));
        }
        Ok(SealedPlan {
            sha256: file.sha256,
            body: file.plan,
            out,
            remote: None,
        })
    }

    /// The first 16 hex digits of the hash: the name of this plan's record directory.
    pub fn short(&self) -> &str {
        &self.sha256[..16.min(self.sha256.len())]
    }

    /// Shard `s` as the episode runner takes it.
    pub fn shard_to_run(&self, s: usize) -> ShardToRun {
        ShardToRun {
            shard: s,
            file: self.body.shards[s].file.clone(),
            episodes: self.body.shards[s].episodes.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episodes(frames: &[usize]) -> Vec<ScannedEpisode> {
        frames
            .iter()
            .enumerate()
            .map(|(i, &f)| ScannedEpisode {
                index: i as u32,
                key: format!("e{i}"),
                path: "p".into(),
                content_sha256: "h".into(),
                frames: f,
            })
            .collect()
    }

    #[test]
    fn shards_are_balanced_by_frames_and_cover_every_episode_once() {
        let list = episodes(&[100, 10, 90, 20, 80, 30, 70, 40]);
        let shards = balance(&list, 4);
        assert_eq!(shards.len(), 2);
        let frames: Vec<usize> = shards.iter().map(|s| s.frames).collect();
        assert_eq!(frames.iter().sum::<usize>(), 440);
        assert!(frames[0].abs_diff(frames[1]) <= 20, "{frames:?}");
        let mut all: Vec<u32> = shards.iter().flat_map(|s| s.episodes.clone()).collect();
        all.sort_unstable();
        assert_eq!(all, (0..8).collect::<Vec<_>>());
        assert_eq!(
            balance(&list, 4),
            shards,
            "the same input gives the same plan"
        );
    }

    #[test]
    fn an_edited_plan_is_refused() {
        let dir = std::env::temp_dir().join(format!("deltavla-plan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let list = episodes(&[5, 6]);
        let body = PlanBody {
            version: PLAN_VERSION,
            prep: "test".into(),
            args: vec!["--dataset".into(), "libero".into()],
            shards: balance(&list, 1),
            episodes: list,
            stages: serde_json::json!([]),
        };
        let sealed = SealedPlan::write(&dir, body, None).unwrap();
        let path = dir.join(PLAN_FILE);
        assert_eq!(SealedPlan::load(&path).unwrap().sha256, sealed.sha256);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace("\"frames\": 5", "\"frames\": 7")).unwrap();
        let err = SealedPlan::load(&path).unwrap_err().to_string();
        assert!(err.contains("edited after `prep plan`"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
