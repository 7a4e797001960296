//! `--source` and `--out` in object storage, for every `prep` command: the source is mirrored to a local
//! directory and read from there; the output is computed in a local staging directory (which keeps the
//! per-episode cache, so a rerun resumes) and published to the prefix. A plan's workers publish shard by
//! shard (`cluster`); a plain `prep run` publishes its finished output with [`publish_run`].

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use deltavla_core::hashing::sha256_file_hex;
use deltavla_core::schema::MANIFEST_FILE;
use deltavla_core::ShardManifest;

use super::{is_remote, mirror, staging_dir, Remote, StoredObject};
use crate::atomic::write_atomic;
use crate::card::{CARD_JSON, CARD_MARKDOWN};
use crate::error::{PipelineError, Result};
use crate::run::RunOptions;

/// What the options pointed at before they were made local.
#[derive(Default)]
pub struct Resolved {
    /// The output prefix; `options.out` is now its staging directory.
    pub out: Option<Arc<Remote>>,
    /// The source URL; `options.source` is now its local mirror.
    pub source: Option<String>,
}

/// Mirrors a remote `--source` and stages a remote `--out`, rewriting `options` to the local copies.
pub fn resolve(options: &mut RunOptions) -> Result<Resolved> {
    let mut resolved = Resolved::default();
    if let Some(source) = &options.source {
        let url = source.display().to_string();
        if is_remote(&url) {
            let dir = staging_dir(&url)?.join("source");
            let copy = mirror::mirror(&url, &dir)?;
            tracing::info!(
                "{url}: {} objects mirrored to {} ({} downloaded)",
                copy.objects,
                copy.dir.display(),
                copy.downloaded
            );
            options.source = Some(copy.dir);
            options.source_url = Some(url.trim_end_matches('/').to_string());
            resolved.source = options.source_url.clone();
        }
    }
    let out = options.out.display().to_string();
    if is_remote(&out) {
        resolved.out = Some(Arc::new(Remote::open(&out)?));
        options.out = staging_dir(&out)?;
    }
    Ok(resolved)
}

/// What a plain run uploaded last, by file: its SHA-256 and the object it became.
const UPLOADED_FILE: &str = ".uploaded.json";

#[derive(serde::Serialize, serde::Deserialize, PartialEq)]
struct Uploaded {
    sha256: String,
    object: StoredObject,
}

/// What [`publish_run`] did.
pub struct Published {
    pub uploaded: usize,
    pub unchanged: usize,
}

/// Publishes a finished plain run from `staging` to `remote`: shards by multipart upload, thumbnails,
/// then the card and, last, the manifest (a reader that finds it finds everything it lists). A file whose
/// bytes and object are unchanged since the last upload is not sent again; objects of earlier runs that
/// the output no longer lists are removed.
pub fn publish_run(remote: &Remote, staging: &Path) -> Result<Published> {
    let manifest = ShardManifest::load(staging).map_err(|e| PipelineError::Other(e.to_string()))?;
    let index_path = staging.join(UPLOADED_FILE);
    let mut index: BTreeMap<String, Uploaded> = std::fs::read_to_string(&index_path)
        .ok()
        .and_then(|text| serde_json::from_str(&text).ok())
        .unwrap_or_default();
    let mut files: Vec<String> = manifest.shards.iter().map(|e| e.file.clone()).collect();
    let thumbnails = local_files(staging, "thumbnails", ".png")?;
    files.extend(thumbnails.iter().cloned());
    let mut published = Published {
        uploaded: 0,
        unchanged: 0,
    };
    for file in &files {
        let path = staging.join(file);
        let sha256 = sha256_file_hex(&path).map_err(|e| PipelineError::io(&path, e))?;
        let same = match index.get(file) {
            Some(last) if last.sha256 == sha256 => {
                remote.head(file)?.as_ref() == Some(&last.object)
            }
            _ => false,
        };
        if same {
            published.unchanged += 1;
            continue;
        }
        let object = if file.ends_with(".parquet") {
            remote.upload(file, &path)?
        } else {
            let bytes = std::fs::read(&path).map_err(|e| PipelineError::io(&path, e))?;
            remote.put(file, &bytes)?
        };
        index.insert(file.clone(), Uploaded { sha256, object });
        published.uploaded += 1;
    }
    let keep = |name: &str| files.iter().any(|f| f == name);
    remote.remove_unlisted("shards", ".parquet", keep)?;
    remote.remove_unlisted("thumbnails", ".png", keep)?;
    index.retain(|file, _| files.contains(file));
    let text =
        serde_json::to_string_pretty(&index).map_err(|e| PipelineError::Other(e.to_string()))?;
    write_atomic(&index_path, text.as_bytes())?;
    for name in [CARD_JSON, CARD_MARKDOWN, MANIFEST_FILE] {
        let path = staging.join(name);
        let bytes = std::fs::read(&path).map_err(|e| PipelineError::io(&path, e))?;
        remote.put(name, &bytes)?;
    }
    Ok(published)
}

/// `prep verify` of an output in object storage: every shard object `shards.json` lists, re-hashed as
/// it streams. The shard count and one line per missing or changed object.
pub fn verify_remote(url: &str) -> Result<(usize, Vec<String>)> {
    let remote = Remote::open(url)?;
    let bytes = remote
        .get(MANIFEST_FILE)?
        .ok_or_else(|| PipelineError::Storage {
            url: remote.url_of(MANIFEST_FILE),
            reason: "no shard manifest here (is this the output of `prep run` or `prep merge`?)"
                .into(),
        })?;
    let manifest: ShardManifest =
        serde_json::from_slice(&bytes).map_err(|e| PipelineError::Storage {
            url: remote.url_of(MANIFEST_FILE),
            reason: format!("not a shard manifest: {e}"),
        })?;
    let mut problems = Vec::new();
    for entry in &manifest.shards {
        match remote.sha256(&entry.file)? {
            None => problems.push(format!("{}: missing", remote.url_of(&entry.file))),
            Some(sha) if sha != entry.sha256 => problems.push(format!(
                "{}: SHA-256 is {sha}, the manifest says {}",
                remote.url_of(&entry.file),
                entry.sha256
            )),
            Some(_) => {}
        }
    }
    Ok((manifest.shards.len(), problems))
}

/// `dir/*{suffix}` under `root`, sorted, as `dir/name`.
fn local_files(root: &Path, dir: &str, suffix: &str) -> Result<Vec<String>> {
    let path = root.join(dir);
    let entries = match std::fs::read_dir(&path) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(PipelineError::io(&path, e)),
    };
    let mut names: Vec<String> = entries
        .flatten()
        .map(|e| format!("{dir}/{}", e.file_name().to_string_lossy()))
        .filter(|name| name.ends_with(suffix))
        .collect();
    names.sort();
    Ok(names)
}
