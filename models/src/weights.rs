//! Checkpoints as they are published, read without conversion: PyTorch `.pth`/`.pt` (a zip of a pickle and raw
//! storages, parsed by `pytorch-reader` without executing anything) and `.safetensors` with the same key names.
//!
//! Models are built from a [`WeightSource`]: each layer asks for its tensors by their checkpoint key and the
//! shape its config implies. Every problem (missing key, wrong shape, key nobody asked for) is collected, and
//! [`WeightSource::finish`] reports them all at once, naming the file. The same code run against
//! [`WeightSource::probe`] records the keys and shapes a config needs without any weights, which is how the
//! key-tree tests compare a config with the official checkpoints' key lists.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use burn::module::Param;
use burn::prelude::*;
use deltavla_core::f16::{f32_from_bf16_bits, f32_from_f16_bits};
use deltavla_core::hashing::sha256_hex;

/// Why a checkpoint could not be used.
#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    #[error("{path}: cannot read the checkpoint: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}: tensor '{key}' has dtype {dtype}, which cannot be used as a weight")]
    Dtype {
        path: PathBuf,
        key: String,
        dtype: String,
    },
    #[error("{path}: the checkpoint does not match the model ({summary}):\n{details}")]
    Mismatch {
        path: PathBuf,
        summary: String,
        details: String,
    },
    #[error("{path}: {reason}")]
    Unsupported { path: PathBuf, reason: String },
}

/// One tensor of a checkpoint, on the host, as f32 (integer buffers such as BatchNorm's
/// `num_batches_tracked` are converted too; nothing reads them as weights).
#[derive(Debug, Clone)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// A checkpoint file's tensors by key, plus the file's SHA-256 for provenance.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub path: PathBuf,
    pub sha256: String,
    pub tensors: BTreeMap<String, HostTensor>,
}

impl Checkpoint {
    /// Reads a `.safetensors` file, or anything else as a PyTorch checkpoint (`torch.save` zip or legacy).
    pub fn open(path: &Path) -> Result<Checkpoint, WeightError> {
        let bytes = std::fs::read(path).map_err(|err| WeightError::Read {
            path: path.to_path_buf(),
            reason: err.to_string(),
        })?;
        let sha256 = sha256_hex(&bytes);
        let is_safetensors = path
            .extension()
            .is_some_and(|ext| ext.eq_ignore_ascii_case("safetensors"));
        let tensors = if is_safetensors {
            read_safetensors(path, &bytes)?
        } else {
            drop(bytes);
            read_pytorch(path)?
        };
        Ok(Checkpoint {
            path: path.to_path_buf(),
            sha256,
            tensors,
        })
    }

    /// A checkpoint of seeded pseudo-random values (uniform in ±0.05) under `keys`, for benchmarks, where
    /// speed does not depend on the weights. Same `seed` → same values.
    pub fn seeded_random(keys: Vec<(String, Vec<usize>)>, seed: u64) -> Checkpoint {
        let mut state = seed.max(1);
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.1
        };
        let tensors = keys
            .into_iter()
            .map(|(key, shape)| {
                let n = shape.iter().product();
                let values = (0..n).map(|_| next()).collect();
                (key, HostTensor { shape, values })
            })
            .collect();
        Checkpoint {
            path: PathBuf::from(format!("seeded-random-{seed:x}")),
            sha256: String::new(),
            tensors,
        }
    }

    /// Keeps only the keys under `prefix` (e.g. `image_encoder.`), with the prefix removed.
    pub fn strip_prefix(mut self, prefix: &str) -> Checkpoint {
        self.tensors = std::mem::take(&mut self.tensors)
            .into_iter()
            .filter_map(|(key, t)| key.strip_prefix(prefix).map(|k| (k.to_string(), t)))
            .collect();
        self
    }

    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.tensors.get(key).map(|t| t.shape.as_slice())
    }
}

fn read_safetensors(
    path: &Path,
    bytes: &[u8],
) -> Result<BTreeMap<String, HostTensor>, WeightError> {
    let file = safetensors::SafeTensors::deserialize(bytes).map_err(|err| WeightError::Read {
        path: path.to_path_buf(),
        reason: format!("not a safetensors file: {err}"),
    })?;
    let mut tensors = BTreeMap::new();
    for (key, view) in file.tensors() {
        use safetensors::Dtype as S;
        let element = match view.dtype() {
            S::F32 => Element::F32,
            S::F64 => Element::F64,
            S::F16 => Element::F16,
            S::BF16 => Element::BF16,
            S::I64 => Element::I64,
            other => {
                return Err(WeightError::Dtype {
                    path: path.to_path_buf(),
                    key,
                    dtype: format!("{other:?}"),
                })
            }
        };
        let values = element.decode(view.data());
        tensors.insert(
            key,
            HostTensor {
                shape: view.shape().to_vec(),
                values,
            },
        );
    }
    Ok(tensors)
}

fn read_pytorch(path: &Path) -> Result<BTreeMap<String, HostTensor>, WeightError> {
    use pytorch_reader::DType as P;
    let reader = pytorch_reader::PytorchReader::new(path).map_err(|err| WeightError::Read {
        path: path.to_path_buf(),
        reason: err.to_string(),
    })?;
    let mut tensors = BTreeMap::new();
    for (key, tensor) in reader.into_tensors() {
        let data = tensor.read().map_err(|err| WeightError::Read {
            path: path.to_path_buf(),
            reason: err.to_string(),
        })?;
        let element = match tensor.dtype() {
            P::F32 => Element::F32,
            P::F64 => Element::F64,
            P::F16 => Element::F16,
            P::BF16 => Element::BF16,
            P::I64 => Element::I64,
            other => {
                return Err(WeightError::Dtype {
                    path: path.to_path_buf(),
                    key,
                    dtype: format!("{other:?}"),
                })
            }
        };
        let values = element.decode(&data);
        tensors.insert(
            key,
            HostTensor {
                shape: tensor.shape().to_vec(),
                values,
            },
        );
    }
    Ok(tensors)
}

/// The element types a weight may be stored in (all converted to f32 on reading).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Element {
    F32,
    F64,
    F16,
    BF16,
    I64,
}

impl Element {
    pub(crate) fn decode(self, data: &[u8]) -> Vec<f32> {
        match self {
            Element::F32 => le_chunks::<4>(data).map(f32::from_le_bytes).collect(),
            Element::F64 => le_chunks::<8>(data)
                .map(|b| f64::from_le_bytes(b) as f32)
                .collect(),
            Element::F16 => le_chunks::<2>(data)
                .map(|b| f32_from_f16_bits(u16::from_le_bytes(b)))
                .collect(),
            Element::BF16 => le_chunks::<2>(data)
                .map(|b| f32_from_bf16_bits(u16::from_le_bytes(b)))
                .collect(),
            Element::I64 => le_chunks::<8>(data)
                .map(|b| i64::from_le_bytes(b) as f32)
                .collect(),
        }
    }
}

/// Fixed-size little-endian element chunks (safetensors is little-endian by definition; pytorch-reader
/// returns native-endian bytes, and every target we build for is little-endian).
fn le_chunks<const N: usize>(data: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
    data.chunks_exact(N).map(|c| {
        let mut out = [0u8; N];
        out.copy_from_slice(c);
        out
    })
}

/// Tensors by key, read when a layer asks for them: a [`Checkpoint`] held in memory, or a sharded
/// Hugging Face directory read one tensor at a time ([`crate::HfCheckpoint`]).
pub trait TensorStore {
    /// The file or directory named in error messages.
    fn location(&self) -> &Path;
    /// Every key, sorted.
    fn keys(&self) -> Vec<String>;
    fn shape(&self, key: &str) -> Option<Vec<usize>>;
    /// The tensor's values as f32 (converted from the stored dtype).
    fn read(&self, key: &str) -> Result<Vec<f32>, WeightError>;
}

impl TensorStore for Checkpoint {
    fn location(&self) -> &Path {
        &self.path
    }

    fn keys(&self) -> Vec<String> {
        self.tensors.keys().cloned().collect()
    }

    fn shape(&self, key: &str) -> Option<Vec<usize>> {
        self.tensors.get(key).map(|t| t.shape.clone())
    }

    fn read(&self, key: &str) -> Result<Vec<f32>, WeightError> {
        match self.tensors.get(key) {
            Some(t) => Ok(t.values.clone()),
            None => Err(WeightError::Read {
                path: self.path.clone(),
                reason: format!("no tensor '{key}'"),
            }),
        }
    }
}

/// Where a model's tensors come from while it is being built.
pub struct WeightSource<'a> {
    checkpoint: Option<&'a dyn TensorStore>,
    device: Device,
    requested: Vec<(String, Vec<usize>)>,
    missing: Vec<String>,
    misshaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    unreadable: Vec<String>,
    /// While set, tensors are checked and counted as used but not loaded (see [`WeightSource::skipping`]).
    skip: bool,
}

impl<'a> WeightSource<'a> {
    pub fn new(checkpoint: &'a dyn TensorStore, device: &Device) -> WeightSource<'a> {
        WeightSource {
            checkpoint: Some(checkpoint),
            device: device.clone(),
            requested: Vec::new(),
            missing: Vec::new(),
            misshaped: Vec::new(),
            unreadable: Vec::new(),
            skip: false,
        }
    }

    /// Records what is asked for and hands out 1-element placeholders: the model built this way is only good
    /// for listing its keys (see [`WeightSource::requested`]).
    pub fn probe(device: &Device) -> WeightSource<'static> {
        WeightSource {
            checkpoint: None,
            device: device.clone(),
            requested: Vec::new(),
            missing: Vec::new(),
            misshaped: Vec::new(),
            unreadable: Vec::new(),
            skip: false,
        }
    }

    /// Runs `build` with loading switched off: every tensor it asks for is checked (present, right shape)
    /// and counted as used, but not read; the layers it builds hold placeholders and must be dropped.
    /// For parts of a checkpoint a model never computes (OpenVLA's unused last ViT block, SigLIP's pooling
    /// head), so they cost neither reading time nor memory yet the key matching stays strict.
    pub fn skipping<T>(&mut self, build: impl FnOnce(&mut Self) -> T) -> T {
        let before = std::mem::replace(&mut self.skip, true);
        let built = build(self);
        self.skip = before;
        built
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The tensor stored under `key`, which must have `shape`.
    pub fn tensor<const D: usize>(&mut self, key: &str, shape: [usize; D]) -> Tensor<D> {
        match self.values(key, shape) {
            Some(values) => Tensor::from_data(TensorData::new(values, shape), &self.device),
            None => Tensor::<D>::zeros([1; D], &self.device),
        }
    }

    /// The `[rows, cols]` matrix under `key`, transposed on the host into a contiguous `[cols, rows]`
    /// tensor (a linear layer's `Wᵀ`: a transposed view would be copied again by every product that
    /// reads it). Problems are recorded as for [`WeightSource::tensor`].
    pub fn matrix_transposed(&mut self, key: &str, [rows, cols]: [usize; 2]) -> Tensor<2> {
        match self.values(key, [rows, cols]) {
            Some(values) => {
                let data = TensorData::new(transpose(&values, rows, cols), [cols, rows]);
                Tensor::from_data(data, &self.device)
            }
            None => Tensor::<2>::zeros([1; 2], &self.device),
        }
    }

    /// The values under `key` if it is present with `shape` and readable (and values are wanted);
    /// otherwise the problem is recorded and `None` returned (the caller then makes a placeholder).
    fn values<const D: usize>(&mut self, key: &str, shape: [usize; D]) -> Option<Vec<f32>> {
        self.requested.push((key.to_string(), shape.to_vec()));
        let checkpoint = self.checkpoint?;
        match checkpoint.shape(key) {
            None => {
                self.missing.push(key.to_string());
                None
            }
            Some(found) if found != shape => {
                self.misshaped
                    .push((key.to_string(), shape.to_vec(), found));
                None
            }
            Some(_) if self.skip => None,
            Some(_) => match checkpoint.read(key) {
                Ok(values) => Some(values),
                Err(err) => {
                    self.unreadable.push(format!("{key}: {err}"));
                    None
                }
            },
        }
    }

    /// A tensor that must be present with `shape` but that the model does not use (BatchNorm's
    /// `num_batches_tracked`): checked and counted as used, not loaded.
    pub fn unused(&mut self, key: &str, shape: &[usize]) {
        self.requested.push((key.to_string(), shape.to_vec()));
        let Some(checkpoint) = self.checkpoint else {
            return;
        };
        match checkpoint.shape(key) {
            None => self.missing.push(key.to_string()),
            Some(found) if found != shape => {
                self.misshaped
                    .push((key.to_string(), shape.to_vec(), found));
            }
            Some(_) => {}
        }
    }

    pub fn param<const D: usize>(&mut self, key: &str, shape: [usize; D]) -> Param<Tensor<D>> {
        Param::from_tensor(self.tensor(key, shape))
    }

    /// Every (key, shape) asked for so far, in the order asked.
    pub fn requested(&self) -> &[(String, Vec<usize>)] {
        &self.requested
    }

    /// Checks that every key was found with the right shape and that the checkpoint holds nothing else
    /// (keys for which `ignored` is true are allowed to be left over, e.g. a SAM checkpoint's prompt encoder).
    pub fn finish(self, ignored: impl Fn(&str) -> bool) -> Result<(), WeightError> {
        let Some(checkpoint) = self.checkpoint else {
            return Ok(());
        };
        let wanted: BTreeSet<&str> = self.requested.iter().map(|(k, _)| k.as_str()).collect();
        let unexpected: Vec<String> = checkpoint
            .keys()
            .into_iter()
            .filter(|k| !wanted.contains(k.as_str()) && !ignored(k))
            .collect();
        if !self.unreadable.is_empty() {
            return Err(WeightError::Read {
                path: checkpoint.location().to_path_buf(),
                reason: self.unreadable.join("; "),
            });
        }
        if self.missing.is_empty() && self.misshaped.is_empty() && unexpected.is_empty() {
            return Ok(());
        }
        let mut details = String::new();
        for key in &self.missing {
            let _ = writeln!(details, "  missing:    {key}");
        }
        for (key, want, found) in &self.misshaped {
            let _ = writeln!(
                details,
                "  mis-shaped: {key}: model expects {want:?}, file has {found:?}"
            );
        }
        for key in &unexpected {
            let shape = checkpoint.shape(key).unwrap_or_default();
            let _ = writeln!(details, "  unexpected: {key} {shape:?}");
        }
        Err(WeightError::Mismatch {
            path: checkpoint.location().to_path_buf(),
            summary: format!(
                "{} missing, {} mis-shaped, {} unexpected",
                self.missing.len(),
                self.misshaped.len(),
                unexpected.len()
            ),
            details,
        })
    }
}

/// `prefix.name`, or `name` when the prefix is empty.
pub fn key(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// The `cols × rows` transpose of a row-major `rows × cols` matrix, in 64×64 tiles so that reads and
/// writes both stay in cache (an element-at-a-time transpose of a 4096 × 11008 matrix strides through
/// memory on every write).
fn transpose(values: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    const TILE: usize = 64;
    let mut out = vec![0f32; values.len()];
    for r0 in (0..rows).step_by(TILE) {
        for c0 in (0..cols).step_by(TILE) {
            for r in r0..(r0 + TILE).min(rows) {
                for c in c0..(c0 + TILE).min(cols) {
                    out[c * rows + r] = values[r * cols + c];
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_transposed_matrix_holds_the_transpose_of_the_stored_one() {
        // Neither side a multiple of the tile.
        let (rows, cols) = (70, 131);
        let checkpoint = Checkpoint::seeded_random(vec![("w".to_string(), vec![rows, cols])], 7);
        let device = Device::flex();
        let mut ws = WeightSource::new(&checkpoint, &device);
        let stored = ws
            .tensor::<2>("w", [rows, cols])
            .into_data()
            .try_to_vec::<f32>();
        let mut ws = WeightSource::new(&checkpoint, &device);
        let transposed = ws
            .matrix_transposed("w", [rows, cols])
            .into_data()
            .try_to_vec::<f32>();
        let (Ok(stored), Ok(transposed)) = (stored, transposed) else {
            panic!("reading the tensors back");
        };
        for r in 0..rows {
            for c in 0..cols {
                assert_eq!(transposed[c * rows + r], stored[r * cols + c], "({r}, {c})");
            }
        }
    }
}
