//! A Hugging Face model directory read as it is published: `model.safetensors`, or sharded
//! `model-0000N-of-0000M.safetensors` files listed by `model.safetensors.index.json` (`weight_map`: key →
//! shard file). Only the shards' headers are read on opening; each tensor is read from its shard when a
//! layer asks for it and converted to f32 on the way (bf16/f16/f32 all accepted), so loading a 15 GB bf16
//! checkpoint never holds more than one tensor on the host.
//!
//! Every inconsistency is an error naming the file: a key the index maps to a shard that does not hold it,
//! a shard key the index does not list, a tensor whose byte range is outside its file or whose size does
//! not match its shape and dtype.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use deltavla_core::hashing::sha256_hex;
use serde_json::Value;

use crate::weights::{Element, TensorStore, WeightError};

pub const INDEX_FILE: &str = "model.safetensors.index.json";
pub const SINGLE_FILE: &str = "model.safetensors";

#[derive(Debug, Clone, Copy, PartialEq)]
enum Stored {
    F32,
    F16,
    BF16,
}

impl Stored {
    fn element(self) -> Element {
        match self {
            Stored::F32 => Element::F32,
            Stored::F16 => Element::F16,
            Stored::BF16 => Element::BF16,
        }
    }

    fn bytes(self) -> usize {
        match self {
            Stored::F32 => 4,
            Stored::F16 | Stored::BF16 => 2,
        }
    }
}

#[derive(Debug, Clone)]
struct Entry {
    file: PathBuf,
    dtype: Stored,
    shape: Vec<usize>,
    /// Absolute byte offset in the file and length.
    offset: u64,
    len: usize,
}

/// A checkpoint directory's tensor table (headers only).
#[derive(Debug, Clone)]
pub struct HfCheckpoint {
    dir: PathBuf,
    entries: BTreeMap<String, Entry>,
    fingerprint: String,
}

fn read_err(path: &Path, reason: impl Into<String>) -> WeightError {
    WeightError::Read {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl HfCheckpoint {
    /// Opens `dir` (sharded with an index, or one `model.safetensors`).
    pub fn open(dir: &Path) -> Result<HfCheckpoint, WeightError> {
        let index_path = dir.join(INDEX_FILE);
        let mut fingerprint_input = Vec::new();
        let shard_of: Option<BTreeMap<String, String>> = if index_path.is_file() {
            let text =
                std::fs::read(&index_path).map_err(|e| read_err(&index_path, e.to_string()))?;
            fingerprint_input.extend_from_slice(&text);
            let json: Value = serde_json::from_slice(&text)
                .map_err(|e| read_err(&index_path, format!("not JSON: {e}")))?;
            let map = json["weight_map"]
                .as_object()
                .ok_or_else(|| read_err(&index_path, "no \"weight_map\" object"))?;
            let mut out = BTreeMap::new();
            for (key, file) in map {
                let file = file.as_str().ok_or_else(|| {
                    read_err(&index_path, format!("weight_map[{key}] is not a file name"))
                })?;
                if file.contains('/') || file.contains('\\') || file.starts_with('.') {
                    return Err(read_err(
                        &index_path,
                        format!("weight_map[{key}] = '{file}' is not a file in the directory"),
                    ));
                }
                out.insert(key.clone(), file.to_string());
            }
            Some(out)
        } else {
            None
        };
        let files: Vec<String> = match &shard_of {
            Some(map) => {
                let mut files: Vec<String> = map.values().cloned().collect();
                files.sort();
                files.dedup();
                files
            }
            None if dir.join(SINGLE_FILE).is_file() => vec![SINGLE_FILE.to_string()],
            None => {
                return Err(read_err(
                    dir,
                    format!("neither {INDEX_FILE} nor {SINGLE_FILE} is in this directory"),
                ))
            }
        };
        let mut entries = BTreeMap::new();
        for name in &files {
            let path = dir.join(name);
            let (header, listed) = read_header(&path)?;
            fingerprint_input.extend_from_slice(name.as_bytes());
            fingerprint_input.extend_from_slice(&header);
            for (key, entry) in listed {
                if let Some(map) = &shard_of {
                    if map.get(&key) != Some(name) {
                        return Err(read_err(
                            &path,
                            format!("holds '{key}', which {INDEX_FILE} does not map to this shard"),
                        ));
                    }
                }
                entries.insert(key, entry);
            }
        }
        if let Some(map) = &shard_of {
            if let Some((key, file)) = map.iter().find(|(k, _)| !entries.contains_key(*k)) {
                return Err(read_err(
                    &dir.join(file),
                    format!("{INDEX_FILE} maps '{key}' to this shard, which does not hold it"),
                ));
            }
        }
        Ok(HfCheckpoint {
            dir: dir.to_path_buf(),
            entries,
            fingerprint: sha256_hex(&fingerprint_input),
        })
    }

    /// SHA-256 of the index and every shard's name and header (dtypes, shapes, offsets). Hashing the
    /// 15 GB of tensor bytes would take minutes at every start; a changed tensor changes the header only
    /// when its shape or dtype changes, so this identifies a checkpoint layout, not its values.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The number of scalar parameters in the checkpoint.
    pub fn parameters(&self) -> usize {
        self.entries
            .values()
            .map(|e| e.shape.iter().product::<usize>())
            .sum()
    }

    /// The shard files, sorted.
    pub fn files(&self) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = self.entries.values().map(|e| e.file.clone()).collect();
        files.sort();
        files.dedup();
        files
    }

    /// Where `key`'s bytes are: (shard file, absolute byte offset, byte length).
    pub fn placement(&self, key: &str) -> Option<(&Path, u64, usize)> {
        self.entries
            .get(key)
            .map(|e| (e.file.as_path(), e.offset, e.len))
    }

    /// The stored dtype of `key` (`"F32"`, `"F16"`, `"BF16"`).
    pub fn dtype(&self, key: &str) -> Option<&'static str> {
        self.entries.get(key).map(|e| match e.dtype {
            Stored::F32 => "F32",
            Stored::F16 => "F16",
            Stored::BF16 => "BF16",
        })
    }
}

impl TensorStore for HfCheckpoint {
    fn location(&self) -> &Path {
        &self.dir
    }

    fn keys(&self) -> Vec<String> {
        self.entries.keys().cloned().collect()
    }

    fn shape(&self, key: &str) -> Option<Vec<usize>> {
        self.entries.get(key).map(|e| e.shape.clone())
    }

    fn read(&self, key: &str) -> Result<Vec<f32>, WeightError> {
        let entry = self
            .entries
            .get(key)
            .ok_or_else(|| read_err(&self.dir, format!("no tensor '{key}'")))?;
        let mut file = File::open(&entry.file).map_err(|e| read_err(&entry.file, e.to_string()))?;
        file.seek(SeekFrom::Start(entry.offset))
            .map_err(|e| read_err(&entry.file, e.to_string()))?;
        let mut bytes = vec![0u8; entry.len];
        file.read_exact(&mut bytes)
            .map_err(|e| read_err(&entry.file, format!("'{key}': {e}")))?;
        Ok(entry.dtype.element().decode(&bytes))
    }
}

/// Largest header accepted (the safetensors format's own limit is 100 MB).
const MAX_HEADER: u64 = 100 << 20;

/// A shard's raw header bytes and its tensor table.
type Header = (Vec<u8>, Vec<(String, Entry)>);

/// Reads a shard's header, every tensor's byte range checked against the file's size.
fn read_header(path: &Path) -> Result<Header, WeightError> {
    let mut file = File::open(path).map_err(|e| read_err(path, e.to_string()))?;
    let size = file
        .metadata()
        .map_err(|e| read_err(path, e.to_string()))?
        .len();
    let mut len_bytes = [0u8; 8];
    file.read_exact(&mut len_bytes)
        .map_err(|e| read_err(path, format!("not a safetensors file: {e}")))?;
    let header_len = u64::from_le_bytes(len_bytes);
    if header_len > MAX_HEADER || 8 + header_len > size {
        return Err(read_err(
            path,
            format!("not a safetensors file: header length {header_len} for a {size}-byte file"),
        ));
    }
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header)
        .map_err(|e| read_err(path, e.to_string()))?;
    let json: Value = serde_json::from_slice(&header)
        .map_err(|e| read_err(path, format!("not a safetensors header: {e}")))?;
    let table = json
        .as_object()
        .ok_or_else(|| read_err(path, "the safetensors header is not an object"))?;
    let data_start = 8 + header_len;
    let mut out = Vec::with_capacity(table.len());
    for (key, info) in table {
        if key == "__metadata__" {
            continue;
        }
        let bad = |what: &str| read_err(path, format!("tensor '{key}': {what}"));
        let dtype = match info["dtype"].as_str() {
            Some("F32") => Stored::F32,
            Some("F16") => Stored::F16,
            Some("BF16") => Stored::BF16,
            Some(other) => {
                return Err(WeightError::Dtype {
                    path: path.to_path_buf(),
                    key: key.clone(),
                    dtype: other.to_string(),
                })
            }
            None => return Err(bad("no dtype")),
        };
        let shape: Vec<usize> = info["shape"]
            .as_array()
            .ok_or_else(|| bad("no shape"))?
            .iter()
            .map(|d| {
                d.as_u64()
                    .map(|d| d as usize)
                    .ok_or_else(|| bad("bad shape"))
            })
            .collect::<Result<_, _>>()?;
        let offsets = info["data_offsets"]
            .as_array()
            .filter(|o| o.len() == 2)
            .ok_or_else(|| bad("no data_offsets"))?;
        let (begin, end) = match (offsets[0].as_u64(), offsets[1].as_u64()) {
            (Some(b), Some(e)) if b <= e => (b, e),
            _ => return Err(bad("bad data_offsets")),
        };
        let want = shape.iter().product::<usize>() * dtype.bytes();
        if (end - begin) as usize != want {
            return Err(bad(&format!(
                "{} bytes stored for shape {shape:?} ({want} expected)",
                end - begin
            )));
        }
        if data_start + end > size {
            return Err(bad(&format!(
                "bytes {begin}..{end} lie outside the file ({size} bytes, truncated?)"
            )));
        }
        out.push((
            key.clone(),
            Entry {
                file: path.to_path_buf(),
                dtype,
                shape,
                offset: data_start + begin,
                len: want,
            },
        ));
    }
    Ok((header, out))
}
