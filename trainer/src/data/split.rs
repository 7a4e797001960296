//! Train / held-out split, stratified by task: an HDF5 suite lists its demos task by task, so "the last N
//! episodes" would hold out one task only. Each task's episodes are shuffled with the run's seed, and
//! held-out episodes are taken one task at a time in a seeded task order until `count` are taken, never the
//! last training episode of the whole set. The task of an episode is its instruction (one per LIBERO task).

use std::collections::BTreeMap;
use std::path::Path;

use super::index::EpisodeEntry;
use super::stream::permutation;
use crate::error::{Result, TrainError};

/// Positions (into the index's episode list) of the training and held-out episodes, each ascending.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    pub train: Vec<usize>,
    pub eval: Vec<usize>,
}

/// Holds out `count` episodes (at most all but one), spread over the tasks.
pub fn stratified_split(episodes: &[EpisodeEntry], count: usize, seed: u64) -> Split {
    let count = count.min(episodes.len().saturating_sub(1));
    let mut tasks: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, e) in episodes.iter().enumerate() {
        tasks.entry(e.instruction.as_str()).or_default().push(i);
    }
    // Seeded order of each task's episodes, and of the tasks.
    let salt = 0x5EED_5B11_7000_0000u64;
    let mut queues: Vec<Vec<usize>> = tasks
        .values()
        .enumerate()
        .map(|(t, members)| {
            permutation(members.len(), seed ^ salt, t as u64 + 1)
                .into_iter()
                .map(|k| members[k])
                .collect()
        })
        .collect();
    let order = permutation(queues.len(), seed ^ salt, 0);
    let mut eval = Vec::with_capacity(count);
    'taking: while eval.len() < count {
        for &t in &order {
            if eval.len() == count {
                break 'taking;
            }
            if let Some(next) = queues[t].pop() {
                eval.push(next);
            }
        }
    }
    eval.sort_unstable();
    let train = (0..episodes.len())
        .filter(|i| eval.binary_search(i).is_err())
        .collect();
    Split { train, eval }
}

/// Writes the split to `path` (JSON: seed, and each side's episode indices and keys), atomically.
pub fn record_split(
    path: &Path,
    episodes: &[EpisodeEntry],
    split: &Split,
    seed: u64,
) -> Result<()> {
    let side = |positions: &[usize]| -> Vec<serde_json::Value> {
        positions
            .iter()
            .map(|&i| serde_json::json!({"episode_index": episodes[i].index, "key": episodes[i].key, "task": episodes[i].instruction}))
            .collect()
    };
    let record = serde_json::json!({
        "seed": seed,
        "stratified_by": "instruction",
        "held_out": side(&split.eval),
        "train_episodes": split.train.len(),
        "train": side(&split.train),
    });
    let text = serde_json::to_string_pretty(&record)
        .map_err(|e| TrainError::shards(path, e.to_string()))?;
    deltavla_core::atomic::write_atomic(path, format!("{text}\n").as_bytes())
        .map_err(|e| TrainError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episodes(tasks: usize, per_task: usize) -> Vec<EpisodeEntry> {
        (0..tasks * per_task)
            .map(|i| EpisodeEntry {
                index: i as u32,
                key: format!("demo_{i}"),
                // Listed task by task, as an HDF5 suite is.
                instruction: format!("task {}", i / per_task),
                frames: 10,
                file: 0,
                row_group: i,
            })
            .collect()
    }

    #[test]
    fn held_out_episodes_cover_the_tasks_and_follow_the_seed() {
        let all = episodes(5, 6);
        let split = stratified_split(&all, 10, 7);
        assert_eq!(split.eval.len(), 10);
        assert_eq!(split.train.len() + split.eval.len(), all.len());
        let mut per_task = BTreeMap::new();
        for &i in &split.eval {
            *per_task.entry(&all[i].instruction).or_insert(0) += 1;
        }
        // Ten held out over five tasks: two from each, not ten from the last task.
        assert_eq!(per_task.len(), 5);
        assert!(per_task.values().all(|&n| n == 2), "{per_task:?}");
        assert_eq!(split, stratified_split(&all, 10, 7));
        assert_ne!(split.eval, stratified_split(&all, 10, 8).eval);
    }

    #[test]
    fn at_least_one_episode_stays_for_training() {
        let all = episodes(1, 3);
        let split = stratified_split(&all, 10, 0);
        assert_eq!((split.train.len(), split.eval.len()), (1, 2));
        assert_eq!(stratified_split(&all, 0, 0).eval, Vec::<usize>::new());
    }
}
