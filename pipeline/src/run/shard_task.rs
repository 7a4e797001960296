//! The shard task: one shard from its labelled episodes. The layout (cameras, dimensions, label columns and
//! their provenance) is fixed by the first shard; a shard whose key — its schema, its episodes and their stage
//! keys — is unchanged since the last run, and whose file still has the recorded hash, is kept as it is.

use std::path::{Path, PathBuf};

use deltavla_core::hashing::{sha256_hex, KeyHasher};
use deltavla_core::{ShardEntry, ShardManifest, SCHEMA_VERSION};
use deltavla_kernels::Engine;

use crate::atomic::write_atomic;
use crate::error::{PipelineError, Result};
use crate::orientation::CANONICAL_ORIENTATION;
use crate::shards::{ShardInput, ShardLayout};
use crate::stages::StageSet;

use super::episode_task::Labelled;

pub(super) struct ShardTask<'a> {
    out: PathBuf,
    stages: &'a StageSet,
    engine: &'static str,
    /// The manifest of the previous run, if any: its unchanged shards are kept.
    previous: Option<ShardManifest>,
    layout: Option<ShardLayout>,
    entries: Vec<ShardEntry>,
    pub(super) written: usize,
    pub(super) unchanged: usize,
}

impl<'a> ShardTask<'a> {
    pub(super) fn new(out: &Path, stages: &'a StageSet, engine: Engine<'_>) -> Self {
        ShardTask {
            out: out.to_path_buf(),
            stages,
            // The shard metadata names the kind of engine only, so shards do not depend on the adapter.
            engine: match engine {
                Engine::CpuReference => "cpu-reference",
                Engine::Wgpu(_) => "wgpu",
            },
            previous: ShardManifest::load(out).ok(),
            layout: None,
            entries: Vec::new(),
            written: 0,
            unchanged: 0,
        }
    }

    /// Writes shard `file` of `episodes` (sorted by episode index), unless it is unchanged.
    pub(super) fn write(&mut self, file: String, episodes: &[Labelled]) -> Result<()> {
        let stages = self.stages;
        let engine = self.engine;
        let layout = self
            .layout
            .get_or_insert_with(|| layout_of(&episodes[0], stages, engine));
        let key = shard_key(layout, episodes)?;
        let path = self.out.join(&file);
        let unchanged = self
            .previous
            .as_ref()
            .and_then(|m| m.shards.iter().find(|e| e.file == file && e.key == key))
            .filter(|e| ShardManifest::check(&self.out, e).is_ok())
            .cloned();
        let entry = match unchanged {
            Some(entry) => {
                self.unchanged += 1;
                entry
            }
            None => {
                let input = ShardInput {
                    episodes: episodes
                        .iter()
                        .map(|l| (&l.episode, l.outputs.iter().collect()))
                        .collect(),
                };
                let (bytes, column_sha256, rows) = layout.write(&input)?;
                write_atomic(&path, &bytes)?;
                self.written += 1;
                ShardEntry {
                    file,
                    sha256: sha256_hex(&bytes),
                    rows,
                    episodes: episodes.iter().map(|l| l.episode.index).collect(),
                    key,
                    column_sha256,
                }
            }
        };
        self.entries.push(entry);
        Ok(())
    }

    /// The entry of the shard written last and the layout (a planned worker records both).
    pub(super) fn last(&self) -> Option<(&ShardEntry, &ShardLayout)> {
        Some((self.entries.last()?, self.layout.as_ref()?))
    }

    /// Removes shards of an earlier run that are no longer part of the output and stores the manifest.
    pub(super) fn finish(self) -> Result<(ShardManifest, ShardLayout)> {
        let Some(layout) = self.layout else {
            return Err(PipelineError::Other(
                "every episode was quarantined; nothing to write".into(),
            ));
        };
        remove_stale_shards(&self.out, &self.entries)?;
        let manifest = ShardManifest {
            schema_version: SCHEMA_VERSION,
            shards: self.entries,
        };
        manifest.store(&self.out)?;
        Ok((manifest, layout))
    }
}

/// The run's layout, from its first episode: its cameras and dimensions, and every stage's columns.
fn layout_of(first: &Labelled, stages: &StageSet, engine: &str) -> ShardLayout {
    ShardLayout {
        cameras: first
            .episode
            .cameras
            .iter()
            .map(|c| c.name.clone())
            .collect(),
        state_dim: first.episode.state_dim,
        action_dim: first.episode.action_dim,
        label_columns: stages
            .stages
            .iter()
            .flat_map(|stage| {
                let provenance = stage.provenance();
                stage
                    .columns_for(&first.episode)
                    .into_iter()
                    .map(move |c| (c, provenance.clone()))
            })
            .collect(),
        orientation: CANONICAL_ORIENTATION.to_string(),
        engine: engine.to_string(),
    }
}

/// A shard's key: its schema, its episodes (index, key, content) and the stage keys that made its columns.
fn shard_key(layout: &ShardLayout, episodes: &[Labelled]) -> Result<String> {
    let mut h = KeyHasher::new("deltavla.shard.v1");
    h.str(&format!("{:?}", layout.schema()?));
    for l in episodes {
        h.field(&l.episode.index.to_le_bytes())
            .str(&l.episode.key)
            .str(&l.content_hash);
        for key in &l.keys {
            h.str(key);
        }
    }
    Ok(h.finish())
}

/// Shards of an earlier run with another shard count are no longer part of the output.
fn remove_stale_shards(out: &Path, keep: &[ShardEntry]) -> Result<()> {
    remove_unlisted(out, "shards", ".parquet", |name| {
        keep.iter().any(|e| e.file == name)
    })
}

/// Removes the files `dir/*{suffix}` of `out` that `keep` (given `dir/name`) does not list: a plain run's
/// stale shards, and a merge's unlisted shards and thumbnails.
pub(crate) fn remove_unlisted(
    out: &Path,
    dir: &str,
    suffix: &str,
    keep: impl Fn(&str) -> bool,
) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(out.join(dir)) else {
        return Ok(());
    };
    for entry in entries.flatten() {
        let name = format!("{dir}/{}", entry.file_name().to_string_lossy());
        if name.ends_with(suffix) && !keep(&name) {
            std::fs::remove_file(entry.path()).map_err(|e| PipelineError::io(entry.path(), e))?;
        }
    }
    Ok(())
}
