//! Object storage for plans, shards and sources: `s3://bucket/prefix`, `gs://bucket/prefix` and
//! `az://container/prefix` through the `object_store` crate, configured from the environment the way
//! each cloud's own tools are (`AWS_ACCESS_KEY_ID`, `AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP`, `GOOGLE_…`,
//! `AZURE_…`). A [`Remote`] is a blocking facade over one prefix of one store: the pipeline's work is
//! synchronous and CPU-bound, so each store drives its requests on its own current-thread runtime.
//!
//! What the pipeline relies on, and S3 guarantees: a whole-object PUT is atomic (readers see the old or the
//! new object), a multipart upload is invisible until it is completed, and a PUT with `If-None-Match: *`
//! (object_store's `PutMode::Create`) fails when the object exists.

pub mod mirror;
pub mod resolve;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use futures::StreamExt;
use object_store::path::Path as Key;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload, WriteMultipart};
use sha2::{Digest, Sha256};

use crate::error::{PipelineError, Result};

/// Parts of a multipart upload: S3's smallest allowed part (all but the last).
const PART_BYTES: usize = 5 * 1024 * 1024;

/// Whether `text` names an object store rather than a local path.
pub fn is_remote(text: &str) -> bool {
    ["s3://", "gs://", "az://", "abfs://", "abfss://"]
        .iter()
        .any(|scheme| text.starts_with(scheme))
}

/// An object's size and entity tag: a record names the upload it made, so a later overwrite is seen.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredObject {
    pub size: u64,
    pub e_tag: Option<String>,
}

/// One prefix of one object store.
pub struct Remote {
    url: String,
    store: Arc<dyn ObjectStore>,
    prefix: Vec<String>,
    runtime: tokio::runtime::Runtime,
}

impl std::fmt::Debug for Remote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.url)
    }
}

fn install_tls_provider() {
    // reqwest is built without a TLS provider of its own; rustls needs one chosen once per process.
    // *ring* offers no post-quantum key exchange (hence the deprecation), which S3 does not need.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    // Fails only when one is installed already, which is as good.
    let _ = provider.install_default();
}

impl Remote {
    /// Opens `url` (`scheme://bucket/prefix`); the credentials and endpoint come from the environment.
    pub fn open(url: &str) -> Result<Remote> {
        install_tls_provider();
        let fail = |reason: String| PipelineError::Storage {
            url: url.to_string(),
            reason,
        };
        let (scheme, rest) = url
            .split_once("://")
            .ok_or_else(|| fail("not an object-store URL".into()))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(fail("the URL names no bucket".into()));
        }
        let bucket_url = format!("{scheme}://{bucket}");
        let store: Arc<dyn ObjectStore> = match scheme {
            "s3" => Arc::new(
                object_store::aws::AmazonS3Builder::from_env()
                    .with_url(&bucket_url)
                    .build()
                    .map_err(|e| fail(e.to_string()))?,
            ),
            "gs" => Arc::new(
                object_store::gcp::GoogleCloudStorageBuilder::from_env()
                    .with_url(&bucket_url)
                    .build()
                    .map_err(|e| fail(e.to_string()))?,
            ),
            "az" | "abfs" | "abfss" => Arc::new(
                object_store::azure::MicrosoftAzureBuilder::from_env()
                    .with_url(&bucket_url)
                    .build()
                    .map_err(|e| fail(e.to_string()))?,
            ),
            other => return Err(fail(format!("unknown scheme `{other}`"))),
        };
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| fail(format!("cannot start the I/O runtime: {e}")))?;
        Ok(Remote {
            url: url.trim_end_matches('/').to_string(),
            store,
            prefix: prefix
                .split('/')
                .filter(|p| !p.is_empty())
                .map(str::to_string)
                .collect(),
            runtime,
        })
    }

    /// The URL of `rel` (a `/`-separated path under the prefix).
    pub fn url_of(&self, rel: &str) -> String {
        format!("{}/{rel}", self.url)
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    fn key(&self, rel: &str) -> Key {
        Key::from_iter(
            self.prefix
                .iter()
                .map(String::as_str)
                .chain(rel.split('/').filter(|p| !p.is_empty())),
        )
    }

    fn error(&self, rel: &str, e: impl std::fmt::Display) -> PipelineError {
        PipelineError::Storage {
            url: self.url_of(rel),
            reason: e.to_string(),
        }
    }

    /// The object's bytes, or `None` when there is none.
    pub fn get(&self, rel: &str) -> Result<Option<Vec<u8>>> {
        let key = self.key(rel);
        self.runtime.block_on(async {
            match self.store.get(&key).await {
                Ok(got) => got
                    .bytes()
                    .await
                    .map(|b| Some(b.to_vec()))
                    .map_err(|e| self.error(rel, e)),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(self.error(rel, e)),
            }
        })
    }

    /// Writes the whole object (one PUT: readers see the old or the new bytes, never a part).
    pub fn put(&self, rel: &str, bytes: &[u8]) -> Result<StoredObject> {
        let key = self.key(rel);
        let result = self
            .runtime
            .block_on(self.store.put(&key, PutPayload::from(bytes.to_vec())))
            .map_err(|e| self.error(rel, e))?;
        Ok(StoredObject {
            size: bytes.len() as u64,
            e_tag: result.e_tag,
        })
    }

    /// Creates the object unless it exists: `true` when this call created it, `false` when another writer
    /// had (S3's `If-None-Match: *`).
    pub fn create(&self, rel: &str, bytes: &[u8]) -> Result<bool> {
        let key = self.key(rel);
        let options = PutOptions {
            mode: PutMode::Create,
            ..PutOptions::default()
        };
        match self.runtime.block_on(self.store.put_opts(
            &key,
            PutPayload::from(bytes.to_vec()),
            options,
        )) {
            Ok(_) => Ok(true),
            Err(object_store::Error::AlreadyExists { .. })
            | Err(object_store::Error::Precondition { .. }) => Ok(false),
            Err(e) => Err(self.error(rel, e)),
        }
    }

    /// Uploads the local file `from` as `rel` by multipart upload: nothing is visible under `rel` until
    /// the last part is in and the upload is completed; an upload cut short is aborted when it can be.
    pub fn upload(&self, rel: &str, from: &Path) -> Result<StoredObject> {
        use std::io::Read;
        let key = self.key(rel);
        let mut file = std::fs::File::open(from).map_err(|e| PipelineError::io(from, e))?;
        self.runtime.block_on(async {
            let upload = self
                .store
                .put_multipart(&key)
                .await
                .map_err(|e| self.error(rel, e))?;
            let mut writer = WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
            let mut buffer = vec![0u8; PART_BYTES];
            let mut size = 0u64;
            loop {
                let read = match file.read(&mut buffer) {
                    Ok(0) => break,
                    Ok(n) => n,
                    Err(e) => {
                        let _ = writer.abort().await;
                        return Err(PipelineError::io(from, e));
                    }
                };
                if let Err(e) = writer.wait_for_capacity(4).await {
                    return Err(self.error(rel, e));
                }
                writer.write(&buffer[..read]);
                size += read as u64;
            }
            let done = writer.finish().await.map_err(|e| self.error(rel, e))?;
            Ok(StoredObject {
                size,
                e_tag: done.e_tag,
            })
        })
    }

    /// The object's size and entity tag, or `None` when there is none.
    pub fn head(&self, rel: &str) -> Result<Option<StoredObject>> {
        let key = self.key(rel);
        match self.runtime.block_on(self.store.head(&key)) {
            Ok(meta) => Ok(Some(StoredObject {
                size: meta.size,
                e_tag: meta.e_tag,
            })),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(self.error(rel, e)),
        }
    }

    /// Every object under `dir` (recursively): its path relative to the prefix, sorted.
    pub fn list(&self, dir: &str) -> Result<Vec<(String, StoredObject)>> {
        let key = self.key(dir);
        let base = self.key("");
        let strip = |location: &Key| -> String {
            let parts: Vec<String> = location.parts().map(|p| p.as_ref().to_string()).collect();
            parts[base.parts().count().min(parts.len())..].join("/")
        };
        let mut listed = self.runtime.block_on(async {
            let mut stream = self.store.list(Some(&key));
            let mut listed = Vec::new();
            while let Some(meta) = stream.next().await {
                let meta = meta.map_err(|e| self.error(dir, e))?;
                listed.push((
                    strip(&meta.location),
                    StoredObject {
                        size: meta.size,
                        e_tag: meta.e_tag,
                    },
                ));
            }
            Ok::<_, PipelineError>(listed)
        })?;
        listed.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(listed)
    }

    pub fn delete(&self, rel: &str) -> Result<()> {
        let key = self.key(rel);
        match self.runtime.block_on(self.store.delete(&key)) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.error(rel, e)),
        }
    }

    /// Removes the objects `dir/*{suffix}` that `keep` (given `dir/name`) does not list: the object-store
    /// twin of the shard writer's `remove_unlisted`.
    pub fn remove_unlisted(
        &self,
        dir: &str,
        suffix: &str,
        keep: impl Fn(&str) -> bool,
    ) -> Result<()> {
        for (name, _) in self.list(dir)? {
            if name.ends_with(suffix) && !keep(&name) {
                self.delete(&name)?;
            }
        }
        Ok(())
    }

    /// The SHA-256 of the object's bytes, read as a stream; `None` when there is none.
    pub fn sha256(&self, rel: &str) -> Result<Option<String>> {
        let key = self.key(rel);
        self.runtime.block_on(async {
            let got = match self.store.get(&key).await {
                Ok(got) => got,
                Err(object_store::Error::NotFound { .. }) => return Ok(None),
                Err(e) => return Err(self.error(rel, e)),
            };
            let mut stream = got.into_stream();
            let mut hasher = Sha256::new();
            while let Some(chunk) = stream.next().await {
                hasher.update(chunk.map_err(|e| self.error(rel, e))?);
            }
            Ok(Some(deltavla_core::hashing::hex(&hasher.finalize())))
        })
    }

    /// Downloads `rel` to the local file `to`, atomically (a temporary file renamed into place).
    pub fn download(&self, rel: &str, to: &Path) -> Result<()> {
        let bytes = self
            .get(rel)?
            .ok_or_else(|| self.error(rel, "no such object"))?;
        if let Some(dir) = to.parent() {
            std::fs::create_dir_all(dir).map_err(|e| PipelineError::io(dir, e))?;
        }
        crate::atomic::write_atomic(to, &bytes)
    }
}

/// A local directory for a remote output's or source's working files: `DELTAVLA_STAGING` if set, else
/// `$XDG_CACHE_HOME/deltavla/staging` (or `~/.cache/…`), then a directory named by the URL's hash, so
/// every run against the same URL on this machine finds its episode cache again.
pub fn staging_dir(url: &str) -> Result<PathBuf> {
    let base = match std::env::var_os("DELTAVLA_STAGING").filter(|v| !v.is_empty()) {
        Some(dir) => PathBuf::from(dir),
        None => {
            let cache = std::env::var_os("XDG_CACHE_HOME")
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
                .or_else(|| {
                    std::env::var_os("HOME")
                        .filter(|v| !v.is_empty())
                        .map(|h| PathBuf::from(h).join(".cache"))
                })
                .ok_or_else(|| {
                    PipelineError::Other(
                        "no staging directory for object-store work: set DELTAVLA_STAGING or HOME"
                            .into(),
                    )
                })?;
            cache.join("deltavla").join("staging")
        }
    };
    let name = deltavla_core::hashing::sha256_hex(url.trim_end_matches('/').as_bytes());
    Ok(base.join(&name[..16]))
}
