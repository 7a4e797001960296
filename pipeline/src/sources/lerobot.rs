//! LeRobot-format datasets as published (v2.x: one Parquet file per episode; v3.x: many episodes per file with
//! offsets in `meta/episodes/`). What the files declare (features, shapes, fps, paths) is read from
//! `meta/info.json`; only the mapping of feature names to roles has defaults, overridable in `LeRobotNames`.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    LargeBinaryArray, ListArray, RecordBatch, StructArray,
};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;

use super::{EpisodeRef, Source};
use crate::episode::{CameraFrames, Episode, MAIN_CAMERA, WRIST_CAMERA};
use crate::error::{PipelineError, Result};

/// Which features play which role. Defaults cover `physical-intelligence/libero` (v2) and LeRobot v3 names.
#[derive(Debug, Clone)]
pub struct LeRobotNames {
    /// (feature name, canonical camera name); the first present feature of each canonical name is used.
    pub cameras: Vec<(String, String)>,
    pub state: Vec<String>,
    pub actions: Vec<String>,
    pub true_motion: String,
}

impl Default for LeRobotNames {
    fn default() -> Self {
        let camera = |feature: &str, name: &str| (feature.to_string(), name.to_string());
        LeRobotNames {
            cameras: vec![
                camera("image", MAIN_CAMERA),
                camera("observation.images.image", MAIN_CAMERA),
                camera("observation.images.agentview", MAIN_CAMERA),
                camera("wrist_image", WRIST_CAMERA),
                camera("observation.images.wrist_image", WRIST_CAMERA),
                camera("observation.images.eye_in_hand", WRIST_CAMERA),
            ],
            state: vec!["state".into(), "observation.state".into()],
            actions: vec!["actions".into(), "action".into()],
            true_motion: "observation.true_motion".into(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// v2.x: `data_path` formatted with `episode_chunk` and `episode_index`.
    PerEpisodeFiles,
    /// v3.x: `meta/episodes/*.parquet` gives each episode's file and row range.
    SharedFiles,
}

pub struct LeRobot {
    root: PathBuf,
    info: Value,
    version: String,
    layout: Layout,
    fps: f32,
    /// (feature, canonical name) of the cameras found, in canonical-name order.
    cameras: Vec<(String, String)>,
    state: String,
    actions: String,
    true_motion: Option<String>,
    tasks: Vec<(i64, String)>,
}

fn bad(path: &Path, episode: Option<&str>, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, episode, reason)
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| PipelineError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| bad(path, None, format!("not valid JSON: {e}")))
}

fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| PipelineError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, line)| {
            serde_json::from_str(line).map_err(|e| bad(path, None, format!("line {}: {e}", n + 1)))
        })
        .collect()
}

/// Formats a LeRobot path template such as `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.
pub fn format_template(
    template: &str,
    values: &[(&str, u64)],
) -> std::result::Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed '{{' in '{template}'"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("unknown field '{name}' in '{template}'"))?;
        let width: usize = spec
            .trim_end_matches('d')
            .trim_start_matches('0')
            .parse()
            .unwrap_or(0);
        if spec.starts_with('0') {
            out.push_str(&format!("{value:0width$}"));
        } else {
            out.push_str(&format!("{value:width$}"));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

impl LeRobot {
    pub fn open(root: &Path) -> Result<Self> {
        Self::open_with(root, &LeRobotNames::default())
    }

    pub fn open_with(root: &Path, names: &LeRobotNames) -> Result<Self> {
        let info_path = root.join("meta/info.json");
        let info = read_json(&info_path)?;
        let missing = |field: &str| {
            bad(
                &info_path,
                None,
                format!("missing or invalid field '{field}'"),
            )
        };
        let version = info["codebase_version"]
            .as_str()
            .ok_or_else(|| missing("codebase_version"))?
            .to_string();
        let layout = if version.starts_with("v2") {
            Layout::PerEpisodeFiles
        } else if version.starts_with("v3") {
            Layout::SharedFiles
        } else {
            return Err(bad(
                &info_path,
                None,
                format!("unsupported codebase_version '{version}' (v2.x and v3.x are read)"),
            ));
        };
        let fps = info["fps"].as_f64().ok_or_else(|| missing("fps"))? as f32;
        // Written so that NaN is refused too.
        if fps.is_nan() || fps <= 0.0 {
            return Err(bad(
                &info_path,
                None,
                format!("fps must be positive, found {fps}"),
            ));
        }
        info["data_path"]
            .as_str()
            .ok_or_else(|| missing("data_path"))?;
        let features = info["features"]
            .as_object()
            .ok_or_else(|| missing("features"))?;

        let mut cameras: Vec<(String, String)> = Vec::new();
        for (feature, canonical) in &names.cameras {
            if let Some(spec) = features.get(feature) {
                if cameras.iter().any(|(_, c)| c == canonical) {
                    continue;
                }
                match spec["dtype"].as_str() {
                    Some("image") => cameras.push((feature.clone(), canonical.clone())),
                    Some("video") => {
                        return Err(bad(
                            &info_path,
                            None,
                            format!("feature '{feature}' is stored as video; MP4 decoding is not supported yet"),
                        ))
                    }
                    other => return Err(bad(&info_path, None, format!("feature '{feature}' has dtype {other:?}, expected image"))),
                }
            }
        }
        if !cameras.iter().any(|(_, c)| c == MAIN_CAMERA) {
            return Err(bad(
                &info_path,
                None,
                format!(
                    "no main camera feature: expected one of {:?}",
                    names
                        .cameras
                        .iter()
                        .filter(|(_, c)| c == MAIN_CAMERA)
                        .map(|(f, _)| f)
                        .collect::<Vec<_>>()
                ),
            ));
        }
        cameras.sort_by(|a, b| a.1.cmp(&b.1));
        let pick = |candidates: &[String], role: &str| -> Result<String> {
            candidates
                .iter()
                .find(|c| features.contains_key(c.as_str()))
                .cloned()
                .ok_or_else(|| {
                    bad(
                        &info_path,
                        None,
                        format!("no {role} feature: expected one of {candidates:?}"),
                    )
                })
        };
        let state = pick(&names.state, "state")?;
        let actions = pick(&names.actions, "action")?;
        let true_motion = features
            .contains_key(&names.true_motion)
            .then(|| names.true_motion.clone());

        let tasks_jsonl = root.join("meta/tasks.jsonl");
        let tasks = if tasks_jsonl.is_file() {
            read_jsonl(&tasks_jsonl)?
                .iter()
                .map(|t| {
                    let index = t["task_index"]
                        .as_i64()
                        .ok_or_else(|| bad(&tasks_jsonl, None, "task without task_index"))?;
                    let text = t["task"]
                        .as_str()
                        .ok_or_else(|| bad(&tasks_jsonl, None, "task without text"))?;
                    Ok((index, text.to_string()))
                })
                .collect::<Result<Vec<_>>>()?
        } else {
            let parquet = root.join("meta/tasks.parquet");
            read_tasks_parquet(&parquet)?
        };
        Ok(LeRobot {
            root: root.to_path_buf(),
            info,
            version,
            layout,
            fps,
            cameras,
            state,
            actions,
            true_motion,
            tasks,
        })
    }

    fn data_path(&self, chunk: u64, file_or_episode: u64) -> Result<PathBuf> {
        let template = self.info["data_path"].as_str().unwrap_or_default();
        let values = [
            ("episode_chunk", chunk),
            ("episode_index", file_or_episode),
            ("chunk_index", chunk),
            ("file_index", file_or_episode),
        ];
        format_template(template, &values)
            .map(|p| self.root.join(p))
            .map_err(|e| bad(&self.root.join("meta/info.json"), None, e))
    }

    fn instruction(&self, task_index: i64, path: &Path, key: &str) -> Result<String> {
        let text = self
            .tasks
            .iter()
            .find(|(i, _)| *i == task_index)
            .map(|(_, t)| t.clone())
            .ok_or_else(|| {
                bad(
                    path,
                    Some(key),
                    format!("task_index {task_index} is not in meta/tasks"),
                )
            })?;
        if text.trim().is_empty() {
            return Err(bad(
                path,
                Some(key),
                format!("task {task_index} has an empty instruction"),
            ));
        }
        Ok(text)
    }
}

fn read_tasks_parquet(path: &Path) -> Result<Vec<(i64, String)>> {
    let batches = read_parquet(path, None)?;
    let mut tasks = Vec::new();
    for batch in &batches {
        let index = column(batch, "task_index", path, None)?;
        let index = index
            .as_any()
            .downcast_ref::<Int64Array>()
            .ok_or_else(|| bad(path, None, "task_index is not int64"))?;
        // v3 stores the task text as the pandas index column, named `task` or `__index_level_0__`.
        let text = batch
            .column_by_name("task")
            .or_else(|| batch.column_by_name("__index_level_0__"))
            .ok_or_else(|| bad(path, None, "no task text column"))?;
        let text = text
            .as_any()
            .downcast_ref::<arrow_array::StringArray>()
            .ok_or_else(|| bad(path, None, "task text is not a string column"))?;
        for row in 0..batch.num_rows() {
            tasks.push((index.value(row), text.value(row).to_string()));
        }
    }
    Ok(tasks)
}

/// Reads a whole Parquet file (all row groups), optionally only some rows.
fn read_parquet(path: &Path, rows: Option<(usize, usize)>) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| PipelineError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| bad(path, None, format!("not a readable Parquet file: {e}")))?;
    let reader = builder
        .with_batch_size(4096)
        .build()
        .map_err(|e| bad(path, None, e.to_string()))?;
    let mut batches = Vec::new();
    let mut seen = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| bad(path, None, format!("corrupt Parquet data: {e}")))?;
        let n = batch.num_rows();
        match rows {
            None => batches.push(batch),
            Some((from, to)) => {
                let start = from.max(seen);
                let end = to.min(seen + n);
                if start < end {
                    batches.push(batch.slice(start - seen, end - start));
                }
            }
        }
        seen += n;
    }
    Ok(batches)
}

fn column(batch: &RecordBatch, name: &str, path: &Path, episode: Option<&str>) -> Result<ArrayRef> {
    batch.column_by_name(name).cloned().ok_or_else(|| {
        bad(
            path,
            episode,
            format!("column '{name}' declared in info.json is missing"),
        )
    })
}

fn binary_values(array: &ArrayRef, path: &Path, episode: &str, name: &str) -> Result<Vec<Vec<u8>>> {
    let bytes = match array.data_type() {
        DataType::Struct(_) => {
            let s = array
                .as_any()
                .downcast_ref::<StructArray>()
                .ok_or_else(|| bad(path, Some(episode), format!("{name}: bad struct")))?;
            s.column_by_name("bytes").cloned().ok_or_else(|| {
                bad(
                    path,
                    Some(episode),
                    format!("{name}: image struct has no 'bytes' field"),
                )
            })?
        }
        _ => array.clone(),
    };
    let rows = bytes.len();
    let get = |row: usize| -> Result<Vec<u8>> {
        if bytes.is_null(row) {
            return Err(bad(
                path,
                Some(episode),
                format!("{name}: frame {row} has no image bytes"),
            ));
        }
        if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
            Ok(b.value(row).to_vec())
        } else if let Some(b) = bytes.as_any().downcast_ref::<LargeBinaryArray>() {
            Ok(b.value(row).to_vec())
        } else {
            Err(bad(
                path,
                Some(episode),
                format!("{name}: image bytes have type {:?}", bytes.data_type()),
            ))
        }
    };
    (0..rows).map(get).collect()
}

/// A vector column (fixed-size or variable list of f32/f64) as rows of f32.
fn vector_values(
    array: &ArrayRef,
    path: &Path,
    episode: &str,
    name: &str,
) -> Result<(Vec<f32>, usize)> {
    let (values, offsets): (ArrayRef, Vec<usize>) =
        if let Some(list) = array.as_any().downcast_ref::<FixedSizeListArray>() {
            let dim = list.value_length() as usize;
            (
                list.values().clone(),
                (0..=list.len()).map(|i| i * dim).collect(),
            )
        } else if let Some(list) = array.as_any().downcast_ref::<ListArray>() {
            (
                list.values().clone(),
                list.value_offsets().iter().map(|&o| o as usize).collect(),
            )
        } else {
            return Err(bad(
                path,
                Some(episode),
                format!(
                    "{name}: expected a list column, found {:?}",
                    array.data_type()
                ),
            ));
        };
    let flat: Vec<f32> = if let Some(v) = values.as_any().downcast_ref::<Float32Array>() {
        v.values().to_vec()
    } else if let Some(v) = values.as_any().downcast_ref::<Float64Array>() {
        v.values().iter().map(|&x| x as f32).collect()
    } else {
        return Err(bad(
            path,
            Some(episode),
            format!(
                "{name}: expected float values, found {:?}",
                values.data_type()
            ),
        ));
    };
    let rows = offsets.len() - 1;
    let dim = if rows == 0 {
        0
    } else {
        offsets[1] - offsets[0]
    };
    let mut out = Vec::with_capacity(rows * dim);
    for row in 0..rows {
        let (a, b) = (offsets[row], offsets[row + 1]);
        if b - a != dim {
            return Err(bad(
                path,
                Some(episode),
                format!("{name}: row {row} has {} values, row 0 has {dim}", b - a),
            ));
        }
        out.extend_from_slice(&flat[a..b]);
    }
    Ok((out, dim))
}

fn int_values(array: &ArrayRef, path: &Path, episode: &str, name: &str) -> Result<Vec<i64>> {
    array
        .as_any()
        .downcast_ref::<Int64Array>()
        .map(|a| a.values().to_vec())
        .ok_or_else(|| {
            bad(
                path,
                Some(episode),
                format!("{name}: expected int64, found {:?}", array.data_type()),
            )
        })
}

/// Decodes PNG/JPEG frames to one RGB buffer; every frame must have the same size.
pub(crate) fn decode_frames(
    encoded: &[Vec<u8>],
    path: &Path,
    episode: &str,
    camera: &str,
) -> Result<CameraFrames> {
    let mut pixels = Vec::new();
    let mut size: Option<(usize, usize)> = None;
    for (t, bytes) in encoded.iter().enumerate() {
        let image = image::load_from_memory(bytes)
            .map_err(|e| {
                bad(
                    path,
                    Some(episode),
                    format!("{camera} frame {t}: cannot decode image: {e}"),
                )
            })?
            .to_rgb8();
        let this = (image.height() as usize, image.width() as usize);
        match size {
            None => size = Some(this),
            Some(first) if first != this => {
                return Err(bad(
                    path,
                    Some(episode),
                    format!(
                        "{camera} frame {t} is {}×{}, frame 0 is {}×{}",
                        this.0, this.1, first.0, first.1
                    ),
                ))
            }
            _ => {}
        }
        pixels.extend_from_slice(image.as_raw());
    }
    let (height, width) = size.unwrap_or((0, 0));
    Ok(CameraFrames {
        name: camera.to_string(),
        height,
        width,
        pixels,
    })
}

impl Source for LeRobot {
    fn describe(&self) -> String {
        format!(
            "LeRobot {} dataset at {}",
            self.version,
            self.root.display()
        )
    }

    fn episodes(&self) -> Result<Vec<EpisodeRef>> {
        let chunks_size = self.info["chunks_size"].as_u64().unwrap_or(1000).max(1);
        match self.layout {
            Layout::PerEpisodeFiles => {
                let path = self.root.join("meta/episodes.jsonl");
                let mut indices: Vec<u64> = read_jsonl(&path)?
                    .iter()
                    .map(|e| {
                        e["episode_index"]
                            .as_u64()
                            .ok_or_else(|| bad(&path, None, "episode without episode_index"))
                    })
                    .collect::<Result<_>>()?;
                indices.sort_unstable();
                indices
                    .into_iter()
                    .map(|e| {
                        let file = self.data_path(e / chunks_size, e)?;
                        Ok(EpisodeRef {
                            key: file
                                .strip_prefix(&self.root)
                                .unwrap_or(&file)
                                .display()
                                .to_string(),
                            path: file,
                            locator: e.to_string(),
                        })
                    })
                    .collect()
            }
            Layout::SharedFiles => {
                let dir = self.root.join("meta/episodes");
                let mut files: Vec<PathBuf> = walk_parquet(&dir)?;
                files.sort();
                let mut refs = Vec::new();
                for file in files {
                    for batch in read_parquet(&file, None)? {
                        let get = |name: &str| -> Result<Vec<i64>> {
                            int_values(&column(&batch, name, &file, None)?, &file, "meta", name)
                        };
                        let (episodes, chunk, file_index, from, to) = (
                            get("episode_index")?,
                            get("data/chunk_index")?,
                            get("data/file_index")?,
                            get("dataset_from_index")?,
                            get("dataset_to_index")?,
                        );
                        for row in 0..episodes.len() {
                            let data = self.data_path(chunk[row] as u64, file_index[row] as u64)?;
                            refs.push((
                                episodes[row],
                                EpisodeRef {
                                    key: format!(
                                        "{}#episode_{}",
                                        data.strip_prefix(&self.root).unwrap_or(&data).display(),
                                        episodes[row]
                                    ),
                                    path: data,
                                    locator: format!("{}:{}:{}", episodes[row], from[row], to[row]),
                                },
                            ));
                        }
                    }
                }
                refs.sort_by_key(|(e, _)| *e);
                Ok(refs.into_iter().map(|(_, r)| r).collect())
            }
        }
    }

    fn load(&self, episode: &EpisodeRef, index: u32) -> Result<Episode> {
        let path = &episode.path;
        let key = episode.key.as_str();
        let (wanted, range) = match self.layout {
            Layout::PerEpisodeFiles => (episode.locator.parse::<i64>().ok(), None),
            Layout::SharedFiles => {
                let parts: Vec<i64> = episode
                    .locator
                    .split(':')
                    .filter_map(|p| p.parse().ok())
                    .collect();
                (
                    parts.first().copied(),
                    parts.get(1).zip(parts.get(2)).map(|(&a, &b)| (a, b)),
                )
            }
        };
        let all = read_parquet(path, None)?;
        let batch = arrow_select_concat(&all, path)?;
        // v3 row ranges are global `index` values; select rows of this episode by episode_index.
        let episode_column = int_values(
            &column(&batch, "episode_index", path, Some(key))?,
            path,
            key,
            "episode_index",
        )?;
        let rows: Vec<usize> = (0..batch.num_rows())
            .filter(|&r| Some(episode_column[r]) == wanted)
            .collect();
        if rows.is_empty() {
            return Err(bad(path, Some(key), "no rows for this episode"));
        }
        if let Some((from, to)) = range {
            if (to - from) as usize != rows.len() {
                return Err(bad(
                    path,
                    Some(key),
                    format!(
                        "meta/episodes says {} frames, the data file has {}",
                        to - from,
                        rows.len()
                    ),
                ));
            }
        }
        if rows[rows.len() - 1] - rows[0] + 1 != rows.len() {
            return Err(bad(
                path,
                Some(key),
                "the episode's rows are not contiguous in the data file",
            ));
        }
        let take = |array: ArrayRef| -> ArrayRef { array.slice(rows[0], rows.len()) };
        let frames = rows.len();
        let mut cameras = Vec::new();
        for (feature, canonical) in &self.cameras {
            let encoded = binary_values(
                &take(column(&batch, feature, path, Some(key))?),
                path,
                key,
                feature,
            )?;
            let frames = decode_frames(&encoded, path, key, canonical)?;
            let declared: Vec<usize> = self.info["features"][feature]["shape"]
                .as_array()
                .map(|dims| {
                    dims.iter()
                        .filter_map(|d| d.as_u64())
                        .map(|d| d as usize)
                        .collect()
                })
                .unwrap_or_default();
            if declared.len() >= 2 && (declared[0], declared[1]) != (frames.height, frames.width) {
                return Err(bad(
                    path,
                    Some(key),
                    format!(
                        "{feature}: frames are {}×{} but info.json declares {}×{}",
                        frames.height, frames.width, declared[0], declared[1]
                    ),
                ));
            }
            cameras.push(frames);
        }
        let (state, state_dim) = vector_values(
            &take(column(&batch, &self.state, path, Some(key))?),
            path,
            key,
            &self.state,
        )?;
        let (actions, action_dim) = vector_values(
            &take(column(&batch, &self.actions, path, Some(key))?),
            path,
            key,
            &self.actions,
        )?;
        let task_index = int_values(
            &take(column(&batch, "task_index", path, Some(key))?),
            path,
            key,
            "task_index",
        )?;
        let true_motion = match &self.true_motion {
            Some(feature) => {
                let encoded = binary_values(
                    &take(column(&batch, feature, path, Some(key))?),
                    path,
                    key,
                    feature,
                )?;
                let mut mask = Vec::new();
                for (t, png) in encoded.iter().enumerate() {
                    let image = image::load_from_memory(png)
                        .map_err(|e| bad(path, Some(key), format!("{feature} frame {t}: {e}")))?
                        .to_luma8();
                    mask.extend(image.as_raw().iter().map(|&v| u8::from(v > 127)));
                }
                Some(mask)
            }
            None => None,
        };
        let first_task = task_index[0];
        if task_index.iter().any(|&t| t != first_task) {
            return Err(bad(
                path,
                Some(key),
                "task_index changes within the episode",
            ));
        }
        let episode = Episode {
            index,
            key: key.to_string(),
            source_path: path.clone(),
            task_index: first_task as u32,
            instruction: self.instruction(first_task, path, key)?,
            fps: self.fps,
            frames,
            cameras,
            actions,
            action_dim,
            state,
            state_dim,
            true_motion,
        };
        crate::validate::validate_episode(&episode)?;
        Ok(episode)
    }
}

fn arrow_select_concat(batches: &[RecordBatch], path: &Path) -> Result<RecordBatch> {
    match batches {
        [] => Err(bad(path, None, "the Parquet file has no rows")),
        [one] => Ok(one.clone()),
        many => arrow_select::concat::concat_batches(&many[0].schema(), many)
            .map_err(|e| bad(path, None, e.to_string())),
    }
}

fn walk_parquet(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| PipelineError::io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| PipelineError::io(dir, e))?;
        let path = entry.path();
        if path.is_dir() {
            out.extend(walk_parquet(&path)?);
        } else if path.extension().is_some_and(|e| e == "parquet") {
            out.push(path);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_format_like_python() {
        let path = format_template(
            "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            &[("episode_chunk", 1), ("episode_index", 1042)],
        )
        .unwrap();
        assert_eq!(path, "data/chunk-001/episode_001042.parquet");
        assert!(format_template("x/{nope}", &[]).is_err());
    }
}
