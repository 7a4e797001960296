//! A dataset in object storage, mirrored to a local directory before it is read: the sources read local
//! files (HDF5, Parquet, MP4 need random access), so `--source s3://…` downloads every object under the
//! prefix once and keeps the copy. An object is downloaded again only when its size or entity tag changed;
//! a plan's content hashes still decide whether an episode is the planned one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{Remote, StoredObject};
use crate::atomic::write_atomic;
use crate::error::{PipelineError, Result};

/// What was downloaded, by path under the prefix, with the object it came from.
const INDEX_FILE: &str = ".deltavla-mirror.json";

/// The local copy of a remote dataset.
pub struct Mirrored {
    pub dir: PathBuf,
    pub objects: usize,
    pub downloaded: usize,
}

/// Mirrors every object under `url` into `dir` (kept between runs).
pub fn mirror(url: &str, dir: &Path) -> Result<Mirrored> {
    let remote = Remote::open(url)?;
    let listed = remote.list("")?;
    if listed.is_empty() {
        return Err(PipelineError::Storage {
            url: url.to_string(),
            reason: "no objects under this prefix".into(),
        });
    }
    std::fs::create_dir_all(dir).map_err(|e| PipelineError::io(dir, e))?;
    let index_path = dir.join(INDEX_FILE);
    let mut index: BTreeMap<String, StoredObject> = std::fs::read_to_string(&index_path)
        .ok()
        .and_then(|text| serde_json::from_str(&text).ok())
        .unwrap_or_default();
    let mut downloaded = 0;
    for (rel, object) in &listed {
        if rel.is_empty() || rel.split('/').any(|part| part == ".." || part == ".") {
            return Err(PipelineError::Storage {
                url: remote.url_of(rel),
                reason: "an object name that is not a plain relative path".into(),
            });
        }
        let local = dir.join(rel);
        let current = index.get(rel) == Some(object)
            && std::fs::metadata(&local).is_ok_and(|m| m.len() == object.size);
        if current {
            continue;
        }
        remote.download(rel, &local)?;
        index.insert(rel.clone(), object.clone());
        downloaded += 1;
    }
    // Objects deleted since the last mirror go from the copy too, or the sources would still list them.
    let gone: Vec<String> = index
        .keys()
        .filter(|rel| !listed.iter().any(|(r, _)| r == *rel))
        .cloned()
        .collect();
    for rel in gone {
        let local = dir.join(&rel);
        match std::fs::remove_file(&local) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(PipelineError::io(&local, e)),
        }
        index.remove(&rel);
    }
    let text =
        serde_json::to_string_pretty(&index).map_err(|e| PipelineError::Other(e.to_string()))?;
    write_atomic(&index_path, text.as_bytes())?;
    Ok(Mirrored {
        dir: dir.to_path_buf(),
        objects: listed.len(),
        downloaded,
    })
}
