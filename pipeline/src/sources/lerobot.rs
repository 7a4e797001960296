//! LeRobot-format datasets as published (v2.x: one Parquet file per episode; v3.x: many episodes per file with
//! offsets in `meta/episodes/`). What the files declare (features, shapes, fps, paths) is read from
//! `meta/info.json`; which feature plays which role has defaults (`Source::defaults`), overridden by `--role`.

use std::path::{Path, PathBuf};

use arrow_array::Int64Array;
use serde_json::Value;

use super::columns::{
    binary_values, column, float_values, int_values, read_one_column, read_parquet, read_row_range,
    vector_values, walk_parquet,
};
use super::image_frames::decode_frames;
use super::video::{decoder_name, VideoDecoders, DEFAULT_TOLERANCE_S};
use super::{
    Defaults, EpisodeRef, Loaded, Locator, Offered, Request, Role, Source, Vector, VideoSpan,
};
use crate::error::{PipelineError, Result};

/// The feature every role takes by default, first present wins: `physical-intelligence/libero` (v2) and
/// LeRobot v3 names.
const DEFAULT_CAMERAS: [(Role, &[&str]); 2] = [
    (
        Role::MainCamera,
        &[
            "image",
            "observation.images.image",
            "observation.images.agentview",
        ],
    ),
    (
        Role::WristCamera,
        &[
            "wrist_image",
            "observation.images.wrist_image",
            "observation.images.eye_in_hand",
        ],
    ),
];
const DEFAULT_STATE: &[&str] = &["state", "observation.state"];
const DEFAULT_ACTION: &[&str] = &["actions", "action"];
/// The instruction is the episode's task text, from `meta/tasks`.
const TASK_TEXT: &str = "task";
/// The embedded sample's ground truth, read when present.
const TRUE_MOTION: &str = "observation.true_motion";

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
    /// The camera features stored as video (`"dtype": "video"`), decoded from `video_path`'s MP4 files.
    video_features: Vec<String>,
    /// The camera features stored as encoded images in the data files (`"dtype": "image"`).
    image_features: Vec<String>,
    /// Features of one number per frame or a vector of them (state, action, …).
    vector_features: Vec<String>,
    videos: VideoDecoders,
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
pub use deltavla_formats::lerobot_meta::format_template;

impl LeRobot {
    pub fn open(root: &Path) -> Result<Self> {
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

        let (mut video_features, mut image_features, mut vector_features) =
            (Vec::new(), Vec::new(), Vec::new());
        for (feature, spec) in features {
            match spec["dtype"].as_str() {
                Some("video") => {
                    info["video_path"]
                        .as_str()
                        .ok_or_else(|| missing("video_path"))?;
                    video_features.push(feature.clone());
                }
                Some("image") if feature != TRUE_MOTION => image_features.push(feature.clone()),
                Some("float32" | "float64") => vector_features.push(feature.clone()),
                _ => {}
            }
        }
        for list in [
            &mut video_features,
            &mut image_features,
            &mut vector_features,
        ] {
            list.sort();
        }
        let true_motion = features
            .contains_key(TRUE_MOTION)
            .then(|| TRUE_MOTION.to_string());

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
            video_features,
            image_features,
            vector_features,
            videos: VideoDecoders::default(),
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

    /// `video_path` for `feature` (v2: chunk and episode; v3: chunk and file).
    fn video_path(&self, feature: &str, chunk: u64, file_or_episode: u64) -> Result<PathBuf> {
        let template = self.info["video_path"]
            .as_str()
            .unwrap_or_default()
            .replace("{video_key}", feature);
        let values = [
            ("episode_chunk", chunk),
            ("episode_index", file_or_episode),
            ("chunk_index", chunk),
            ("file_index", file_or_episode),
        ];
        format_template(&template, &values)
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

impl Source for LeRobot {
    fn describe(&self) -> String {
        let storage = if self.video_features.is_empty() {
            "images in Parquet".to_string()
        } else {
            let mut codecs: Vec<&str> = self
                .video_features
                .iter()
                .map(|f| {
                    self.info["features"][f]["info"]["video.codec"]
                        .as_str()
                        .unwrap_or("unknown codec")
                })
                .collect();
            codecs.dedup();
            format!("{} video decoded by {}", codecs.join(" + "), decoder_name())
        };
        format!(
            "LeRobot {} dataset at {} ({storage})",
            self.version,
            self.root.display()
        )
    }

    fn offered(&self) -> Result<Offered> {
        let mut cameras = self.video_features.clone();
        cameras.extend(self.image_features.iter().cloned());
        cameras.sort();
        Ok(Offered {
            cameras,
            vectors: self.vector_features.clone(),
            texts: vec![TASK_TEXT.to_string()],
            markers: Vec::new(),
        })
    }

    fn defaults(&self) -> Defaults {
        let names = |list: &[&str]| list.iter().map(|n| n.to_string()).collect();
        let mut defaults: Defaults = DEFAULT_CAMERAS
            .iter()
            .map(|(role, list)| (*role, names(list)))
            .collect();
        defaults.push((Role::State, names(DEFAULT_STATE)));
        defaults.push((Role::Action, names(DEFAULT_ACTION)));
        defaults.push((Role::Instruction, names(&[TASK_TEXT])));
        defaults
    }

    fn episodes(&self, request: &Request) -> Result<Vec<EpisodeRef>> {
        let requested_videos: Vec<&str> = request
            .cameras()
            .into_iter()
            .map(|(_, feature)| feature)
            .filter(|f| self.video_features.iter().any(|v| v == f))
            .collect();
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
                            locator: Locator::LeRobotEpisode(e as i64),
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
                        let mut videos: Vec<Vec<VideoSpan>> = vec![Vec::new(); episodes.len()];
                        for &feature in &requested_videos {
                            let key = |field: &str| format!("videos/{feature}/{field}");
                            let (chunks, files) =
                                (get(&key("chunk_index"))?, get(&key("file_index"))?);
                            let name = key("from_timestamp");
                            let starts = float_values(
                                &column(&batch, &name, &file, None)?,
                                &file,
                                "meta",
                                &name,
                            )?;
                            for row in 0..episodes.len() {
                                videos[row].push(VideoSpan {
                                    feature: feature.to_string(),
                                    path: self.video_path(
                                        feature,
                                        chunks[row] as u64,
                                        files[row] as u64,
                                    )?,
                                    from_timestamp: starts[row],
                                });
                            }
                        }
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
                                    locator: Locator::LeRobotRows {
                                        episode: episodes[row],
                                        from: from[row],
                                        to: to[row],
                                        videos: std::mem::take(&mut videos[row]),
                                    },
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

    fn load(&self, episode: &EpisodeRef, request: &Request) -> Result<Loaded> {
        let path = &episode.path;
        let key = episode.key.as_str();
        let (wanted, range, spans) = match &episode.locator {
            Locator::LeRobotEpisode(e) => (*e, None, None),
            Locator::LeRobotRows {
                episode,
                from,
                to,
                videos,
            } => (*episode, Some((*from, *to)), Some(videos.as_slice())),
            other => {
                return Err(bad(
                    path,
                    Some(key),
                    format!("not a LeRobot episode locator: {other:?}"),
                ))
            }
        };
        // Find the episode's rows from the episode_index column alone, then decode only the row groups
        // that hold them (a v3 file holds many episodes).
        let mut episode_column = Vec::new();
        for batch in read_one_column(path, "episode_index")? {
            episode_column.extend(int_values(
                &column(&batch, "episode_index", path, Some(key))?,
                path,
                key,
                "episode_index",
            )?);
        }
        let rows: Vec<usize> = (0..episode_column.len())
            .filter(|&r| episode_column[r] == wanted)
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
        let batch = read_row_range(path, rows[0], rows.len())?;
        // The episode's rows of a column.
        let rows_of = |name: &str| column(&batch, name, path, Some(key));
        let mut cameras = Vec::new();
        for (canonical, feature) in request.cameras() {
            let frames = if self.video_features.iter().any(|v| v == feature) {
                let timestamps = float_values(&rows_of("timestamp")?, path, key, "timestamp")?;
                // v2: one file per episode, its own time line; v3: the episode's span of a shared file.
                let (video, offset, shared) = match spans {
                    None => {
                        let chunks_size = self.info["chunks_size"].as_u64().unwrap_or(1000).max(1);
                        let e = wanted as u64;
                        (self.video_path(feature, e / chunks_size, e)?, 0.0, false)
                    }
                    Some(spans) => {
                        let span =
                            spans.iter().find(|s| s.feature == feature).ok_or_else(|| {
                                bad(
                                    path,
                                    Some(key),
                                    format!("meta/episodes has no video span for {feature}"),
                                )
                            })?;
                        (span.path.clone(), span.from_timestamp, true)
                    }
                };
                let queries: Vec<f64> = timestamps.iter().map(|t| offset + t).collect();
                self.videos.frames_at(
                    &video,
                    key,
                    canonical,
                    &queries,
                    DEFAULT_TOLERANCE_S,
                    shared,
                )?
            } else {
                let encoded = binary_values(&rows_of(feature)?, path, key, feature)?;
                decode_frames(&encoded, path, key, canonical)?
            };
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
        let mut vectors = Vec::new();
        for name in request.vector_names() {
            let (values, dim) = vector_values(&rows_of(name)?, path, key, name)?;
            vectors.push(Vector {
                name: name.to_string(),
                values,
                dim,
            });
        }
        let task_index = int_values(&rows_of("task_index")?, path, key, "task_index")?;
        let true_motion = match &self.true_motion {
            Some(feature) => {
                let encoded = binary_values(&rows_of(feature)?, path, key, feature)?;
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
        let instruction = match &request.roles.instruction {
            Some(_) => Some(self.instruction(first_task, path, key)?),
            None => None,
        };
        Ok(Loaded {
            fps: self.fps,
            task_index: first_task as u32,
            instruction,
            cameras,
            vectors,
            true_motion,
        })
    }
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
