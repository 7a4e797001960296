//! The staged DAG's building blocks: a stage declares its name, version, parameters, inputs (cameras and
//! earlier stages), producer and output columns; its per-episode output is cached under a content key, so reruns only compute what is missing.
//!
//! Cache layout: `<out>/.cache/<stage>/<key>.safetensors`, one file per (stage, episode), written atomically.
//! The key hashes the episode's content, the stage's name, version and parameters, the weights' SHA-256 and
//! the keys of the stages it reads, so any change to any of them recomputes exactly what it affects.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::atomic::write_atomic;
use crate::episode::Episode;
use crate::error::{PipelineError, Result};
use deltavla_core::hashing::KeyHasher;
pub use deltavla_core::{Element, Provenance};

/// The safetensors dtype a column element is cached as.
fn safetensors_dtype(element: Element) -> safetensors::Dtype {
    match element {
        Element::F32 => safetensors::Dtype::F32,
        Element::F16 => safetensors::Dtype::F16,
        Element::U8 => safetensors::Dtype::U8,
        Element::U32 => safetensors::Dtype::U32,
    }
}

/// One output column of a stage: a fixed-shape value per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ColumnSpec {
    pub name: &'static str,
    pub element: Element,
    /// Shape of one frame's value.
    pub shape: Vec<usize>,
    /// Shown in the schema docs and the shard metadata.
    pub meaning: &'static str,
}

impl ColumnSpec {
    pub fn values_per_frame(&self) -> usize {
        self.shape.iter().product()
    }
}

/// A stage's output for one episode: per column, `frames × values_per_frame` elements as little-endian bytes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StageOutput {
    pub columns: Vec<(String, Element, Vec<usize>, Vec<u8>)>,
}

impl StageOutput {
    pub fn push_f32(&mut self, name: &str, shape: Vec<usize>, values: &[f32]) {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.columns
            .push((name.to_string(), Element::F32, shape, bytes));
    }

    /// Rounds to f16 (round to nearest even) and stores the bit patterns.
    pub fn push_f16(&mut self, name: &str, shape: Vec<usize>, values: &[f32]) {
        self.columns.push((
            name.to_string(),
            Element::F16,
            shape,
            deltavla_core::f16::f16_le_bytes(values),
        ));
    }

    pub fn push_u8(&mut self, name: &str, shape: Vec<usize>, values: Vec<u8>) {
        self.columns
            .push((name.to_string(), Element::U8, shape, values));
    }

    pub fn push_u32(&mut self, name: &str, shape: Vec<usize>, values: &[u32]) {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.columns
            .push((name.to_string(), Element::U32, shape, bytes));
    }

    pub fn column(&self, name: &str) -> Option<&(String, Element, Vec<usize>, Vec<u8>)> {
        self.columns.iter().find(|c| c.0 == name)
    }

    pub fn f32s(&self, name: &str) -> Option<Vec<f32>> {
        self.column(name).filter(|c| c.1 == Element::F32).map(|c| {
            c.3.chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        })
    }

    pub fn u8s(&self, name: &str) -> Option<&[u8]> {
        self.column(name)
            .filter(|c| c.1 == Element::U8)
            .map(|c| c.3.as_slice())
    }

    fn to_safetensors(&self, metadata: HashMap<String, String>) -> Result<Vec<u8>> {
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = self
            .columns
            .iter()
            .map(|(name, element, shape, bytes)| {
                safetensors::tensor::TensorView::new(
                    safetensors_dtype(*element),
                    shape.clone(),
                    bytes,
                )
                .map(|view| (name.clone(), view))
                .map_err(|e| PipelineError::Other(format!("stage output column {name}: {e}")))
            })
            .collect::<Result<_>>()?;
        safetensors::serialize(views, Some(metadata))
            .map_err(|e| PipelineError::Other(e.to_string()))
    }

    fn from_safetensors(
        path: &Path,
        bytes: &[u8],
    ) -> Result<(StageOutput, HashMap<String, String>)> {
        let corrupt = |reason: String| {
            PipelineError::input(path, None, format!("corrupt cache entry: {reason}"))
        };
        let (_, header) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let file =
            safetensors::SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
        let mut names: Vec<String> = file.names().into_iter().map(|s| s.to_string()).collect();
        // Column order is part of the output; it is stored in the metadata (safetensors sorts names).
        if let Some(order) = metadata.get("columns") {
            names = order.split(',').map(str::to_string).collect();
        }
        let mut output = StageOutput::default();
        for name in names {
            let view = file.tensor(&name).map_err(|e| corrupt(e.to_string()))?;
            let element = match view.dtype() {
                safetensors::Dtype::F32 => Element::F32,
                safetensors::Dtype::F16 => Element::F16,
                safetensors::Dtype::U8 => Element::U8,
                safetensors::Dtype::U32 => Element::U32,
                other => return Err(corrupt(format!("unexpected dtype {other:?}"))),
            };
            output
                .columns
                .push((name, element, view.shape().to_vec(), view.data().to_vec()));
        }
        Ok((output, metadata))
    }
}

/// Everything a stage may need to run.
pub struct StageContext<'a> {
    pub engine: deltavla_kernels::Engine<'a>,
}

/// Something a stage reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageInput {
    /// A camera's frames (`observation.images.<camera>`).
    Camera(&'static str),
    /// The output of an earlier stage, by name: its cache key is part of this stage's key, so a change
    /// upstream recomputes this stage too, and `run` receives its output.
    Stage(&'static str),
}

impl StageInput {
    /// How the input is named in the data card.
    pub fn describe(&self) -> String {
        match self {
            StageInput::Camera(camera) => deltavla_core::schema::column::image(camera),
            StageInput::Stage(stage) => format!("stage {stage}"),
        }
    }
}

/// Who made a stage's columns: recorded, with the stage's name, version and parameters, as the columns'
/// [`Provenance`].
#[derive(Debug, Clone, PartialEq)]
pub struct Producer {
    /// The algorithm or model (with its weights file).
    pub name: String,
    pub licence: String,
    /// SHA-256 of the weights, for model stages; part of the cache key.
    pub weights_sha256: Option<String>,
}

/// The outputs of the stages an episode's stage declared as inputs.
pub struct Upstream<'a> {
    outputs: Vec<(&'static str, &'a StageOutput)>,
}

impl<'a> Upstream<'a> {
    pub fn new(outputs: Vec<(&'static str, &'a StageOutput)>) -> Self {
        Upstream { outputs }
    }

    /// The output of stage `name`; an error if the stage did not declare it as an input.
    pub fn output(&self, name: &str) -> Result<&'a StageOutput> {
        self.outputs
            .iter()
            .find(|(stage, _)| *stage == name)
            .map(|(_, output)| *output)
            .ok_or_else(|| {
                PipelineError::Other(format!(
                    "stage output '{name}' was read but not declared as an input"
                ))
            })
    }
}

/// A node of the DAG: one file under `stages/` and one line in the registry (`stages/mod.rs`).
pub trait Stage: Sync {
    fn name(&self) -> &'static str;
    /// Bumped whenever the stage's output for the same inputs and parameters changes.
    fn version(&self) -> u32;
    /// Canonical parameters (keys sorted), recorded in the key, the shard metadata and the data card.
    fn params(&self) -> serde_json::Value;
    /// What the stage reads. Stage inputs must come earlier in the registry.
    fn inputs(&self) -> Vec<StageInput>;
    /// Who makes the columns: algorithm or model, licence, weights.
    fn producer(&self) -> Producer;
    /// The columns for a dataset whose first episode is `episode` (shapes may follow the frame size).
    fn columns_for(&self, episode: &Episode) -> Vec<ColumnSpec>;
    /// The stage's output for one episode; `upstream` holds the outputs of its declared stage inputs.
    fn run(
        &self,
        context: &StageContext<'_>,
        episode: &Episode,
        upstream: &Upstream<'_>,
    ) -> Result<StageOutput>;

    /// The provenance recorded for every column the stage makes.
    fn provenance(&self) -> Provenance {
        let producer = self.producer();
        Provenance {
            licence: producer.licence,
            params: self.params(),
            producer: producer.name,
            stage: self.name().to_string(),
            stage_version: self.version(),
            weights_sha256: producer.weights_sha256,
        }
    }

    /// The names of the stages this one reads.
    fn upstream_stages(&self) -> Vec<&'static str> {
        self.inputs()
            .into_iter()
            .filter_map(|input| match input {
                StageInput::Stage(name) => Some(name),
                StageInput::Camera(_) => None,
            })
            .collect()
    }
}

/// The content hash of an episode: everything a stage can read, nothing about where it came from.
pub fn episode_content_hash(episode: &Episode) -> String {
    let mut h = KeyHasher::new("deltavla.episode.v1");
    h.str(&episode.instruction)
        .field(&episode.task_index.to_le_bytes())
        .f32s(&[episode.fps])
        .field(&(episode.frames as u64).to_le_bytes());
    for camera in &episode.cameras {
        h.str(&camera.name)
            .field(&(camera.height as u64).to_le_bytes())
            .field(&(camera.width as u64).to_le_bytes())
            .field(&camera.pixels);
    }
    h.field(&(episode.action_dim as u64).to_le_bytes())
        .f32s(&episode.actions);
    h.field(&(episode.state_dim as u64).to_le_bytes())
        .f32s(&episode.state);
    match &episode.true_motion {
        Some(mask) => h.str("true_motion").field(mask),
        None => h.str("no_true_motion"),
    };
    h.finish()
}

/// The cache key of `stage` on an episode with this content hash, given the keys of its stage inputs
/// (in the order it declares them).
pub fn stage_key(stage: &dyn Stage, content_hash: &str, upstream_keys: &[&str]) -> String {
    let mut h = KeyHasher::new("deltavla.stage.v1");
    h.str(stage.name())
        .field(&stage.version().to_le_bytes())
        .str(&stage.params().to_string())
        .str(
            stage
                .producer()
                .weights_sha256
                .as_deref()
                .unwrap_or("no weights"),
        )
        .str(content_hash);
    for key in upstream_keys {
        h.str("upstream").str(key);
    }
    h.finish()
}

/// The per-stage cache under an output directory.
pub struct Cache {
    root: PathBuf,
}

impl Cache {
    pub fn new(out: &Path) -> Self {
        Cache {
            root: out.join(".cache"),
        }
    }

    fn path(&self, stage: &str, key: &str) -> PathBuf {
        self.root.join(stage).join(format!("{key}.safetensors"))
    }

    /// The cached output, or `None` when absent. An entry that does not parse or carries another key is
    /// treated as absent (and will be overwritten), never as data.
    pub fn load(&self, stage: &str, key: &str) -> Option<StageOutput> {
        let path = self.path(stage, key);
        let bytes = std::fs::read(&path).ok()?;
        let (output, metadata) = StageOutput::from_safetensors(&path, &bytes).ok()?;
        (metadata.get("key").map(String::as_str) == Some(key)).then_some(output)
    }

    pub fn store(&self, stage: &str, key: &str, output: &StageOutput) -> Result<()> {
        let mut metadata = HashMap::new();
        metadata.insert("stage".to_string(), stage.to_string());
        metadata.insert("key".to_string(), key.to_string());
        let order: Vec<&str> = output.columns.iter().map(|c| c.0.as_str()).collect();
        metadata.insert("columns".to_string(), order.join(","));
        write_atomic(&self.path(stage, key), &output.to_safetensors(metadata)?)
    }
}

/// Runs `stage` on `episode` unless its output under `key` is cached; returns the output and whether it was
/// computed.
pub fn run_cached(
    cache: &Cache,
    stage: &dyn Stage,
    key: &str,
    context: &StageContext<'_>,
    episode: &Episode,
    upstream: &Upstream<'_>,
) -> Result<(StageOutput, bool)> {
    if let Some(output) = cache.load(stage.name(), key) {
        return Ok((output, false));
    }
    let output = stage.run(context, episode, upstream)?;
    cache.store(stage.name(), key, &output)?;
    Ok((output, true))
}
