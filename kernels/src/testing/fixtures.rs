//! Reader for the golden fixtures in `../shared/fixtures` (or `$FIXTURES_DIR`): `manifest.json` describes every
//! fixture (config, tensors, tolerances); `*.safetensors` files hold the tensors.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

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

    /// The fixture `consumer` declares it reads. Reading anything the declaration does not name panics, and
    /// when the last handle on the fixture is dropped, every declared file must have been opened and every
    /// manifest tensor a declared pattern matches must have been read (see [`Consumer`]).
    pub fn fixture(&self, consumer: &Consumer) -> Fixture {
        let name = consumer.fixture;
        let json = self.root["fixtures"]
            .get(name)
            .unwrap_or_else(|| panic!("manifest.json has no fixture '{name}'"))
            .clone();
        let listed: Vec<String> = json["tensors"]
            .as_object()
            .map(|t| t.keys().cloned().collect())
            .unwrap_or_default();
        for role in consumer.files {
            assert!(
                json["files"].get(role).is_some(),
                "{name}: the test declares it reads files.{role}, which the manifest does not list"
            );
        }
        for pattern in consumer.tensors {
            assert!(
                listed.iter().any(|t| glob_matches(pattern, t)),
                "{name}: the test declares it reads tensors '{pattern}', which match no tensor of the manifest"
            );
        }
        Fixture {
            name: name.to_string(),
            dir: self.dir.clone(),
            json,
            reads: Arc::new(Reads {
                consumer: *consumer,
                listed,
                seen: Mutex::new(Seen::default()),
            }),
        }
    }
}

/// What one test reads from one fixture: files by their `files` role, tensors by name, where `*` matches any
/// run of characters (`"*_x"`, `"layer*_out"`). Tests open fixtures only through a declaration, so
/// `fixture_consumers` (in this crate's tests) can check, from the sources, that the declarations together
/// cover every fixture, file and tensor of the manifest, and the reader checks at run time that each test
/// reads exactly what it declares.
#[derive(Debug, Clone, Copy)]
pub struct Consumer {
    pub fixture: &'static str,
    pub files: &'static [&'static str],
    pub tensors: &'static [&'static str],
}

impl Consumer {
    /// Whether one of the declared tensor patterns matches `name`.
    pub fn declares_tensor(&self, name: &str) -> bool {
        self.tensors
            .iter()
            .any(|pattern| glob_matches(pattern, name))
    }
}

/// `*` matches any run of characters (including none); every other character matches itself.
pub fn glob_matches(pattern: &str, name: &str) -> bool {
    match pattern.split_once('*') {
        None => pattern == name,
        Some((head, rest)) => {
            let Some(tail) = name.strip_prefix(head) else {
                return false;
            };
            (0..=tail.len())
                .filter(|&i| tail.is_char_boundary(i))
                .any(|i| glob_matches(rest, &tail[i..]))
        }
    }
}

#[derive(Default)]
struct Seen {
    files: BTreeSet<String>,
    tensors: BTreeSet<String>,
}

/// The reads of one opened fixture, shared by the fixture and the tensor files opened from it.
struct Reads {
    consumer: Consumer,
    listed: Vec<String>,
    seen: Mutex<Seen>,
}

impl Reads {
    fn file(&self, role: &str) {
        assert!(
            self.consumer.files.contains(&role),
            "{}: the test opens files.{role} but its Consumer declaration does not list it",
            self.consumer.fixture
        );
        self.lock().files.insert(role.to_string());
    }

    fn tensor(&self, name: &str) {
        assert!(
            self.consumer.declares_tensor(name),
            "{}: the test reads tensor '{name}' but its Consumer declaration matches no such name",
            self.consumer.fixture
        );
        self.lock().tensors.insert(name.to_string());
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Seen> {
        self.seen
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

impl Drop for Reads {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return;
        }
        let seen = self.lock();
        let unopened: Vec<&str> = (self.consumer.files.iter())
            .filter(|role| !seen.files.contains(**role))
            .copied()
            .collect();
        let unread: Vec<&String> = (self.listed.iter())
            .filter(|t| self.consumer.declares_tensor(t))
            .filter(|t| !seen.tensors.contains(*t))
            .collect();
        assert!(
            unopened.is_empty() && unread.is_empty(),
            "{}: the test declared reads it never made: files {unopened:?}, tensors {unread:?}",
            self.consumer.fixture
        );
    }
}

/// An official checkpoint's key listing, `<model>.json` in [`checkpoint_keys_dir`]: the parsed file and its
/// keys with their shapes.
pub struct KeyListing {
    pub json: Value,
    pub keys: BTreeMap<String, Vec<usize>>,
}

/// Reads the key listing of `model` (a name under the manifest's `checkpoint_keys`).
pub fn checkpoint_listing(model: &str) -> KeyListing {
    let path = checkpoint_keys_dir().join(format!("{model}.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|err| {
        panic!(
            "cannot read {} ({err}); set CHECKPOINT_KEYS_DIR",
            path.display()
        )
    });
    let json: Value = serde_json::from_str(&text)
        .unwrap_or_else(|err| panic!("{}: not valid JSON: {err}", path.display()));
    let keys = json["keys"]
        .as_object()
        .unwrap_or_else(|| panic!("{}: no 'keys' object", path.display()))
        .iter()
        .map(|(key, entry)| {
            // `{"shape": [...], ...}`, or the shape alone (the OpenVLA listing's form).
            let shape = (entry["shape"].as_array().or(entry.as_array()))
                .unwrap_or_else(|| panic!("{}: {key} has no shape", path.display()))
                .iter()
                .map(|d| as_usize(d, key))
                .collect();
            (key.clone(), shape)
        })
        .collect();
    KeyListing { json, keys }
}

/// The differences between a port's key tree and a checkpoint's (`key → shape`), one line each; empty when
/// they are equal.
pub fn key_tree_diff(
    port: &BTreeMap<String, Vec<usize>>,
    checkpoint: &BTreeMap<String, Vec<usize>>,
) -> String {
    let mut out = String::new();
    for (k, s) in port {
        match checkpoint.get(k) {
            None => out += &format!("  only in the port: {k} {s:?}\n"),
            Some(t) if t != s => {
                out += &format!("  shape differs: {k} port {s:?} checkpoint {t:?}\n")
            }
            _ => {}
        }
    }
    for (k, s) in checkpoint {
        if !port.contains_key(k) {
            out += &format!("  only in the checkpoint: {k} {s:?}\n");
        }
    }
    out
}

/// One entry of `manifest.json`'s `fixtures`.
pub struct Fixture {
    pub name: String,
    pub dir: PathBuf,
    pub json: Value,
    reads: Arc<Reads>,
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

    /// The path of the file the manifest names under `files.<role>` (e.g. "weights", "weights_pth").
    pub fn file(&self, role: &str) -> PathBuf {
        self.reads.file(role);
        let file = self.json["files"][role]
            .as_str()
            .unwrap_or_else(|| panic!("{}: manifest names no '{role}' file", self.name));
        self.dir.join(file)
    }

    /// Opens the safetensors file the manifest names under `files.<role>` (e.g. "io").
    pub fn tensors(&self, role: &str) -> TensorFile {
        let mut file = TensorFile::open(&self.file(role));
        file.reads = Some(self.reads.clone());
        file
    }

    /// The names of the tensors the manifest lists for this fixture.
    pub fn tensor_names(&self) -> &[String] {
        &self.reads.listed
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
    reads: Option<Arc<Reads>>,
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
            reads: None,
        }
    }

    fn view(&self, name: &str) -> (safetensors::Dtype, Vec<usize>, Vec<u8>) {
        if let Some(reads) = &self.reads {
            reads.tensor(name);
        }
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
