//! Reader for the golden fixtures in `../shared/fixtures` (or `$FIXTURES_DIR`): `manifest.json` describes every
//! fixture (config, tensors, tolerances); `*.safetensors` files hold the tensors.

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::Tolerance;

/// The fixture directory: `$FIXTURES_DIR` if set, else `../shared/fixtures` beside the repository.
/// Relative paths are taken relative to the repository root (tests run from their crate's directory).
pub fn fixtures_dir() -> PathBuf {
    let repo_root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let configured = std::env::var_os("FIXTURES_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/fixtures"));
    if configured.is_absolute() {
        configured
    } else {
        repo_root.join(configured)
    }
}

/// The folder of official checkpoint key listings: `$CHECKPOINT_KEYS_DIR` if set, else
/// `../shared/fixtures/checkpoint_keys` beside the repository. It is found on its own path, not through
/// `$FIXTURES_DIR`, so another fixture set can be tested against the same listings.
pub fn checkpoint_keys_dir() -> PathBuf {
    let repo_root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let configured = std::env::var_os("CHECKPOINT_KEYS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/fixtures/checkpoint_keys"));
    if configured.is_absolute() {
        configured
    } else {
        repo_root.join(configured)
    }
}

/// `manifest.json`, parsed.
pub struct Manifest {
    dir: PathBuf,
    root: Value,
}

impl Manifest {
    pub fn load() -> Manifest {
        let dir = fixtures_dir();
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).unwrap_or_else(|err| {
            panic!(
                "cannot read {} ({err}); set FIXTURES_DIR to the golden-fixture directory",
                path.display()
            )
        });
        let root = serde_json::from_str(&text)
            .unwrap_or_else(|err| panic!("{}: not valid JSON: {err}", path.display()));
        Manifest { dir, root }
    }

    /// The manifest's `checkpoint_keys` entry for `model`, if this fixture set lists one.
    pub fn checkpoint_keys(&self, model: &str) -> Option<&Value> {
        self.root["checkpoint_keys"].get(model)
    }

    pub fn fixture(&self, name: &str) -> Fixture {
        let json = self.root["fixtures"]
            .get(name)
            .unwrap_or_else(|| panic!("manifest.json has no fixture '{name}'"))
            .clone();
        Fixture {
            name: name.to_string(),
            dir: self.dir.clone(),
            json,
        }
    }
}

/// One entry of `manifest.json`'s `fixtures`.
pub struct Fixture {
    pub name: String,
    pub dir: PathBuf,
    pub json: Value,
}

impl Fixture {
    pub fn config(&self) -> &Value {
        &self.json["config"]
    }

    /// The config object whose key starts with `prefix` (the reference fixtures key their constructor
    /// arguments by the class or attribute they configure, e.g. `pretrained = DinoVisionTransformer`).
    pub fn config_section(&self, prefix: &str) -> &Value {
        self.config()
            .as_object()
            .and_then(|o| o.iter().find(|(k, _)| k.starts_with(prefix)))
            .map(|(_, v)| v)
            .unwrap_or_else(|| panic!("{}: config has no '{prefix}…' section", self.name))
    }

    /// A required config value, as a `usize`.
    pub fn config_usize(&self, key: &str) -> usize {
        as_usize(&self.config()[key], &format!("{}.config.{key}", self.name))
    }

    /// The manifest's description of one tensor (shape, dtype, role, tolerance).
    pub fn tensor_meta(&self, tensor: &str) -> &Value {
        self.json["tensors"]
            .get(tensor)
            .unwrap_or_else(|| panic!("{}: manifest lists no tensor '{tensor}'", self.name))
    }

    /// The tolerance the manifest gives for `tensor`; integer and boolean tensors without one are exact.
    pub fn tolerance(&self, tensor: &str) -> Tolerance {
        let meta = self.tensor_meta(tensor);
        match meta.get("tolerance") {
            Some(t) => Tolerance {
                max_abs: t["max_abs"]
                    .as_f64()
                    .unwrap_or_else(|| panic!("{tensor}: tolerance.max_abs")),
                max_rel: t["max_rel"]
                    .as_f64()
                    .unwrap_or_else(|| panic!("{tensor}: tolerance.max_rel")),
            },
            None => {
                let dtype = meta["dtype"].as_str().unwrap_or("");
                assert!(
                    !dtype.starts_with("float"),
                    "{}: float tensor '{tensor}' has no tolerance in the manifest",
                    self.name
                );
                Tolerance::EXACT
            }
        }
    }

    /// The shape the manifest declares for `tensor`.
    pub fn shape(&self, tensor: &str) -> Vec<usize> {
        self.tensor_meta(tensor)["shape"]
            .as_array()
            .unwrap_or_else(|| panic!("{tensor}: no shape in manifest"))
            .iter()
            .map(|d| as_usize(d, tensor))
            .collect()
    }

    /// Opens the safetensors file the manifest names under `files.<role>` (e.g. "io", "weights").
    pub fn tensors(&self, role: &str) -> TensorFile {
        let file = self.json["files"][role]
            .as_str()
            .unwrap_or_else(|| panic!("{}: manifest names no '{role}' file", self.name));
        TensorFile::open(&self.dir.join(file))
    }
}

pub fn as_usize(value: &Value, what: &str) -> usize {
    value
        .as_u64()
        .unwrap_or_else(|| panic!("{what}: expected a non-negative integer, found {value}"))
        as usize
}

/// A whole safetensors file in memory.
pub struct TensorFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

/// One tensor, converted to a plain vector.
#[derive(Debug, Clone)]
pub struct Tensor<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl TensorFile {
    pub fn open(path: &Path) -> TensorFile {
        let bytes = std::fs::read(path)
            .unwrap_or_else(|err| panic!("cannot read {}: {err}", path.display()));
        TensorFile {
            path: path.to_path_buf(),
            bytes,
        }
    }

    fn view(&self, name: &str) -> (safetensors::Dtype, Vec<usize>, Vec<u8>) {
        let file = safetensors::SafeTensors::deserialize(&self.bytes)
            .unwrap_or_else(|err| panic!("{}: not a safetensors file: {err}", self.path.display()));
        let view = file
            .tensor(name)
            .unwrap_or_else(|err| panic!("{}: no tensor '{name}': {err}", self.path.display()));
        (view.dtype(), view.shape().to_vec(), view.data().to_vec())
    }

    pub fn f32(&self, name: &str) -> Tensor<f32> {
        let (dtype, shape, data) = self.view(name);
        assert_eq!(dtype, safetensors::Dtype::F32, "{name}: expected float32");
        let data = data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Tensor { shape, data }
    }

    pub fn u8(&self, name: &str) -> Tensor<u8> {
        let (dtype, shape, data) = self.view(name);
        assert_eq!(dtype, safetensors::Dtype::U8, "{name}: expected uint8");
        Tensor { shape, data }
    }

    /// A bool tensor (one byte per value, 0 or 1).
    pub fn bool(&self, name: &str) -> Tensor<bool> {
        let (dtype, shape, data) = self.view(name);
        assert_eq!(dtype, safetensors::Dtype::BOOL, "{name}: expected bool");
        Tensor {
            shape,
            data: data.into_iter().map(|b| b != 0).collect(),
        }
    }

    pub fn i64(&self, name: &str) -> Tensor<i64> {
        let (dtype, shape, data) = self.view(name);
        assert_eq!(dtype, safetensors::Dtype::I64, "{name}: expected int64");
        let data = data
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
            .collect();
        Tensor { shape, data }
    }
}
