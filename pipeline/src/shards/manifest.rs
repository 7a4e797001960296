//! The shard manifest (`<out>/shards.json`): every shard file with its SHA-256, rows and episodes. Written
//! last and atomically; `prep verify` re-hashes the files against it.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::error::{PipelineError, Result};
use crate::hashing::sha256_hex;

pub const MANIFEST_FILE: &str = "shards.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// Path relative to the output directory.
    pub file: String,
    pub sha256: String,
    pub rows: usize,
    pub episodes: Vec<u32>,
    /// The key the shard was built from (its inputs' cache keys); a rerun with the same key skips it.
    pub key: String,
    /// SHA-256 per column of the values written, so a changed column can be named.
    pub column_sha256: std::collections::BTreeMap<String, String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardManifest {
    pub schema_version: u32,
    pub shards: Vec<ShardEntry>,
}

impl ShardManifest {
    pub fn load(out: &Path) -> Result<ShardManifest> {
        let path = out.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| PipelineError::io(&path, e))?;
        serde_json::from_str(&text)
            .map_err(|e| PipelineError::input(&path, None, format!("not a shard manifest: {e}")))
    }

    pub fn store(&self, out: &Path) -> Result<()> {
        let text =
            serde_json::to_string_pretty(self).map_err(|e| PipelineError::Other(e.to_string()))?;
        write_atomic(&out.join(MANIFEST_FILE), format!("{text}\n").as_bytes())
    }

    /// Re-hashes every shard; returns one line per problem (missing file, hash mismatch).
    pub fn verify(&self, out: &Path) -> Vec<String> {
        let mut problems = Vec::new();
        for shard in &self.shards {
            let path = out.join(&shard.file);
            match std::fs::read(&path) {
                Err(e) => problems.push(format!("{}: cannot read: {e}", path.display())),
                Ok(bytes) => {
                    let actual = sha256_hex(&bytes);
                    if actual != shard.sha256 {
                        problems.push(format!(
                            "{}: SHA-256 is {actual}, the manifest says {}",
                            path.display(),
                            shard.sha256
                        ));
                    }
                }
            }
        }
        problems
    }
}
