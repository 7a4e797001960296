//! The shard manifest (`<out>/shards.json`): every shard file with its SHA-256, rows and episodes. `prep`
//! writes it last and atomically; `prep verify` and `train` re-hash the files against it before using them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::hashing::{sha256_file_hex, sha256_hex};
use crate::schema::MANIFEST_FILE;

/// A manifest that cannot be read, parsed or written; names the file.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a shard manifest: {reason}")]
    Format { path: PathBuf, reason: String },
}

impl ManifestError {
    /// The manifest file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            ManifestError::Io { path, .. } | ManifestError::Format { path, .. } => path,
        }
    }
}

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
    pub column_sha256: BTreeMap<String, String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardManifest {
    pub schema_version: u32,
    pub shards: Vec<ShardEntry>,
}

/// A shard whose bytes are not the ones the manifest lists.
#[derive(Debug, Clone, PartialEq)]
pub enum ShardProblem {
    Unreadable {
        path: PathBuf,
        reason: String,
    },
    HashMismatch {
        path: PathBuf,
        actual: String,
        expected: String,
    },
}

impl std::fmt::Display for ShardProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ShardProblem::Unreadable { path, reason } => {
                write!(f, "{}: cannot read: {reason}", path.display())
            }
            ShardProblem::HashMismatch {
                path,
                actual,
                expected,
            } => write!(
                f,
                "{}: SHA-256 is {actual}, the manifest says {expected}",
                path.display()
            ),
        }
    }
}

impl ShardManifest {
    /// The manifest file of output directory `out`.
    pub fn path(out: &Path) -> PathBuf {
        out.join(MANIFEST_FILE)
    }

    pub fn load(out: &Path) -> Result<ShardManifest, ManifestError> {
        let path = Self::path(out);
        let text = std::fs::read_to_string(&path).map_err(|source| ManifestError::Io {
            path: path.clone(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| ManifestError::Format {
            path,
            reason: e.to_string(),
        })
    }

    pub fn store(&self, out: &Path) -> Result<(), ManifestError> {
        let path = Self::path(out);
        let text = serde_json::to_string_pretty(self).map_err(|e| ManifestError::Format {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        write_atomic(&path, format!("{text}\n").as_bytes())
            .map_err(|source| ManifestError::Io { path, source })
    }

    /// Re-hashes the shard `entry` of output directory `out`; its bytes when they match the manifest.
    pub fn read_verified(out: &Path, entry: &ShardEntry) -> Result<Vec<u8>, ShardProblem> {
        let path = out.join(&entry.file);
        let bytes = std::fs::read(&path).map_err(|e| ShardProblem::Unreadable {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let actual = sha256_hex(&bytes);
        if actual != entry.sha256 {
            return Err(ShardProblem::HashMismatch {
                path,
                actual,
                expected: entry.sha256.clone(),
            });
        }
        Ok(bytes)
    }

    /// Re-hashes the shard `entry` of output directory `out` without holding it in memory.
    pub fn check(out: &Path, entry: &ShardEntry) -> Result<(), ShardProblem> {
        let path = out.join(&entry.file);
        let actual = sha256_file_hex(&path).map_err(|e| ShardProblem::Unreadable {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        if actual != entry.sha256 {
            return Err(ShardProblem::HashMismatch {
                path,
                actual,
                expected: entry.sha256.clone(),
            });
        }
        Ok(())
    }

    /// Re-hashes every shard; one problem per missing or changed file.
    pub fn verify(&self, out: &Path) -> Vec<ShardProblem> {
        self.shards
            .iter()
            .filter_map(|shard| Self::check(out, shard).err())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn store_load_and_verify() {
        let out = std::env::temp_dir().join(format!("deltavla-manifest-{}", std::process::id()));
        std::fs::create_dir_all(out.join("shards")).unwrap();
        std::fs::write(out.join("shards/a.parquet"), b"shard bytes").unwrap();
        let manifest = ShardManifest {
            schema_version: 1,
            shards: vec![ShardEntry {
                file: "shards/a.parquet".into(),
                sha256: sha256_hex(b"shard bytes"),
                rows: 3,
                episodes: vec![0],
                key: "k".into(),
                column_sha256: BTreeMap::new(),
            }],
        };
        manifest.store(&out).unwrap();
        assert_eq!(ShardManifest::load(&out).unwrap(), manifest);
        assert!(manifest.verify(&out).is_empty());
        std::fs::write(out.join("shards/a.parquet"), b"other bytes").unwrap();
        let problems = manifest.verify(&out);
        assert!(
            matches!(problems[..], [ShardProblem::HashMismatch { .. }]),
            "{problems:?}"
        );
        std::fs::remove_file(out.join("shards/a.parquet")).unwrap();
        assert!(matches!(
            manifest.verify(&out)[..],
            [ShardProblem::Unreadable { .. }]
        ));
        std::fs::write(ShardManifest::path(&out), b"{").unwrap();
        let err = ShardManifest::load(&out).unwrap_err();
        assert!(err.to_string().contains("not a shard manifest"), "{err}");
        assert_eq!(err.path(), ShardManifest::path(&out));
        std::fs::remove_dir_all(&out).unwrap();
    }
}
