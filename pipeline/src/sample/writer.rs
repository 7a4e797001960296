//! Writes the embedded sample to disk: episodes 0..lerobot in LeRobot v2 layout, the rest as LIBERO HDF5
//! files (frames upside-down, as the originals are). Output bytes depend only on the spec.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{BinaryBuilder, FixedSizeListBuilder, Float32Builder, StringBuilder};
use arrow_array::{ArrayRef, Float32Array, Int64Array, RecordBatch, StructArray};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;

use super::scene::{Scene, SIZE};
use crate::atomic::write_atomic;
use crate::error::{PipelineError, Result};
use crate::orientation::{rotate_180, rotate_180_plane};

/// What the embedded sample contains.
#[derive(Debug, Clone)]
pub struct SampleSpec {
    /// Episodes written in LeRobot v2 layout (the first ones).
    pub lerobot_episodes: usize,
    /// Episodes written as LIBERO HDF5 files (one demo per file, like a task file with one demo).
    pub hdf5_episodes: usize,
    pub frames: usize,
    pub fps: f32,
    /// Gap and threshold (agentview pixels) used for the recorded true motion.
    pub motion_gap: usize,
    pub motion_threshold_px: f32,
}

impl Default for SampleSpec {
    fn default() -> Self {
        SampleSpec {
            lerobot_episodes: 2,
            hdf5_episodes: 2,
            frames: 24,
            fps: 20.0,
            motion_gap: 3,
            // τ = 1 px at 224 px is 128/224 px in the 128-px frame.
            motion_threshold_px: 128.0 / 224.0,
        }
    }
}

/// Marker written last: a directory with it holds a complete sample of this spec.
const COMPLETE_MARKER: &str = "SAMPLE_COMPLETE";

/// Writes the sample under `dir` (`dir/lerobot`, `dir/hdf5`) unless a complete one of the same spec is there.
/// Returns the two source directories.
pub fn write_embedded_sample(dir: &Path, spec: &SampleSpec) -> Result<(PathBuf, PathBuf)> {
    let lerobot = dir.join("lerobot");
    let hdf5 = dir.join("hdf5");
    let marker = dir.join(COMPLETE_MARKER);
    let description = format!("{spec:?}");
    if std::fs::read_to_string(&marker).ok().as_deref() == Some(description.as_str()) {
        return Ok((lerobot, hdf5));
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| PipelineError::io(dir, e))?;
    }
    let scenes: Vec<Scene> = (0..spec.lerobot_episodes + spec.hdf5_episodes)
        .map(|seed| Scene::generate(seed as u64, spec.frames))
        .collect();
    write_lerobot(&lerobot, &scenes[..spec.lerobot_episodes], spec)?;
    for (k, scene) in scenes[spec.lerobot_episodes..].iter().enumerate() {
        let path = hdf5.join(format!("sample_task_{k}_demo.hdf5"));
        write_hdf5(&path, std::slice::from_ref(scene), spec)?;
    }
    write_atomic(&marker, description.as_bytes())?;
    Ok((lerobot, hdf5))
}

fn png(pixels: &[u8], width: u32, height: u32, color: image::ExtendedColorType) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(pixels, width, height, color)
    .map_err(|e| PipelineError::Other(format!("PNG encoding failed: {e}")))?;
    Ok(out)
}

fn image_struct(frames: &[Vec<u8>], episode: usize, name: &str, gray: bool) -> Result<ArrayRef> {
    let mut bytes = BinaryBuilder::new();
    let mut paths = StringBuilder::new();
    for (t, frame) in frames.iter().enumerate() {
        let color = if gray {
            image::ExtendedColorType::L8
        } else {
            image::ExtendedColorType::Rgb8
        };
        bytes.append_value(png(frame, SIZE as u32, SIZE as u32, color)?);
        paths.append_value(format!("episode_{episode:06}/{name}/frame_{t:06}.png"));
    }
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    let array = StructArray::new(
        fields,
        vec![
            Arc::new(bytes.finish()) as ArrayRef,
            Arc::new(paths.finish()) as ArrayRef,
        ],
        None,
    );
    Ok(Arc::new(array))
}

fn vectors(rows: &[Vec<f32>], dim: usize) -> ArrayRef {
    let mut builder = FixedSizeListBuilder::new(Float32Builder::new(), dim as i32);
    for row in rows {
        builder.values().append_slice(row);
        builder.append(true);
    }
    Arc::new(builder.finish())
}

fn image_type() -> DataType {
    DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]))
}

fn list_type(dim: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float32, true)),
        dim as i32,
    )
}

fn write_lerobot(dir: &Path, scenes: &[Scene], spec: &SampleSpec) -> Result<()> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("image", image_type(), true),
        Field::new("wrist_image", image_type(), true),
        Field::new("state", list_type(8), true),
        Field::new("actions", list_type(7), true),
        Field::new("observation.true_motion", image_type(), true),
        Field::new("timestamp", DataType::Float32, true),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("index", DataType::Int64, true),
        Field::new("task_index", DataType::Int64, true),
    ]));
    let mut tasks = String::new();
    let mut episodes = String::new();
    let mut global = 0i64;
    for (e, scene) in scenes.iter().enumerate() {
        let t_all = 0..spec.frames;
        let agent: Vec<Vec<u8>> = t_all.clone().map(|t| scene.render_agentview(t)).collect();
        let wrist: Vec<Vec<u8>> = t_all.clone().map(|t| scene.render_wrist(t)).collect();
        let motion: Vec<Vec<u8>> = t_all
            .clone()
            .map(|t| {
                let mask = scene.true_motion(t, spec.motion_gap, spec.motion_threshold_px);
                mask.into_iter().map(|m| m * 255).collect()
            })
            .collect();
        let states: Vec<Vec<f32>> = t_all.clone().map(|t| scene.state(t).to_vec()).collect();
        let actions: Vec<Vec<f32>> = t_all.clone().map(|t| scene.action(t).to_vec()).collect();
        let n = spec.frames as i64;
        let columns: Vec<ArrayRef> = vec![
            image_struct(&agent, e, "image", false)?,
            image_struct(&wrist, e, "wrist_image", false)?,
            vectors(&states, 8),
            vectors(&actions, 7),
            image_struct(&motion, e, "true_motion", true)?,
            Arc::new(Float32Array::from_iter_values(
                (0..n).map(|t| t as f32 / spec.fps),
            )),
            Arc::new(Int64Array::from_iter_values(0..n)),
            Arc::new(Int64Array::from_iter_values((0..n).map(|_| e as i64))),
            Arc::new(Int64Array::from_iter_values(global..global + n)),
            Arc::new(Int64Array::from_iter_values((0..n).map(|_| e as i64))),
        ];
        global += n;
        let batch = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| PipelineError::Other(e.to_string()))?;
        let properties = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_created_by("deltavla embedded sample".to_string())
            .build();
        let mut bytes = Vec::new();
        let mut writer = ArrowWriter::try_new(&mut bytes, schema.clone(), Some(properties))
            .map_err(|e| PipelineError::Other(e.to_string()))?;
        writer
            .write(&batch)
            .map_err(|e| PipelineError::Other(e.to_string()))?;
        writer
            .close()
            .map_err(|e| PipelineError::Other(e.to_string()))?;
        write_atomic(
            &dir.join(format!("data/chunk-000/episode_{e:06}.parquet")),
            &bytes,
        )?;
        tasks.push_str(&format!(
            "{}\n",
            json!({"task_index": e, "task": scene.instruction})
        ));
        episodes.push_str(&format!(
            "{}\n",
            json!({"episode_index": e, "tasks": [scene.instruction], "length": spec.frames})
        ));
    }
    let image_feature = json!({"dtype": "image", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channel"]});
    let info = json!({
        "codebase_version": "v2.0",
        "robot_type": "panda",
        "total_episodes": scenes.len(),
        "total_frames": global,
        "total_tasks": scenes.len(),
        "chunks_size": 1000,
        "fps": spec.fps,
        "splits": {"train": format!("0:{}", scenes.len())},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "features": {
            "image": image_feature,
            "wrist_image": image_feature,
            "state": {"dtype": "float32", "shape": [8], "names": ["state"]},
            "actions": {"dtype": "float32", "shape": [7], "names": ["actions"]},
            "observation.true_motion": {"dtype": "true_motion_png", "shape": [SIZE, SIZE],
                "names": ["height", "width"], "note": "synthetic sample only: 255 where the agentview pixel really moves"},
            "timestamp": {"dtype": "float32", "shape": [1], "names": null},
            "frame_index": {"dtype": "int64", "shape": [1], "names": null},
            "episode_index": {"dtype": "int64", "shape": [1], "names": null},
            "index": {"dtype": "int64", "shape": [1], "names": null},
            "task_index": {"dtype": "int64", "shape": [1], "names": null}
        }
    });
    let pretty =
        serde_json::to_string_pretty(&info).map_err(|e| PipelineError::Other(e.to_string()))?;
    write_atomic(&dir.join("meta/info.json"), pretty.as_bytes())?;
    write_atomic(&dir.join("meta/tasks.jsonl"), tasks.as_bytes())?;
    write_atomic(&dir.join("meta/episodes.jsonl"), episodes.as_bytes())?;
    Ok(())
}

fn hdf5_error(path: &Path, e: hdf5::Error) -> PipelineError {
    PipelineError::Other(format!("{}: HDF5 write failed: {e}", path.display()))
}

fn write_hdf5(path: &Path, scenes: &[Scene], spec: &SampleSpec) -> Result<()> {
    let parent = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| PipelineError::io(parent, e))?;
    let temporary = parent.join(format!(
        ".{}.tmp",
        path.file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default()
    ));
    let err = |e| hdf5_error(path, e);
    {
        let file = hdf5::File::create(&temporary).map_err(err)?;
        let data = file.create_group("data").map_err(err)?;
        let info = json!({"language_instruction": scenes[0].instruction, "problem_name": "deltavla_synthetic"}).to_string();
        let value: hdf5::types::VarLenUnicode = info
            .parse()
            .map_err(|e| PipelineError::Other(format!("problem_info: {e:?}")))?;
        data.new_attr::<hdf5::types::VarLenUnicode>()
            .create("problem_info")
            .map_err(err)?
            .write_scalar(&value)
            .map_err(err)?;
        for (d, scene) in scenes.iter().enumerate() {
            let demo = data.create_group(&format!("demo_{d}")).map_err(err)?;
            let obs = demo.create_group("obs").map_err(err)?;
            let t = spec.frames;
            let mut agent: Vec<u8> = (0..t).flat_map(|i| scene.render_agentview(i)).collect();
            let mut wrist: Vec<u8> = (0..t).flat_map(|i| scene.render_wrist(i)).collect();
            let mut motion: Vec<u8> = (0..t)
                .flat_map(|i| scene.true_motion(i, spec.motion_gap, spec.motion_threshold_px))
                .collect();
            // The original LIBERO files store frames upside-down.
            rotate_180(&mut agent, SIZE, SIZE);
            rotate_180(&mut wrist, SIZE, SIZE);
            rotate_180_plane(&mut motion, SIZE, SIZE);
            let write_u8 =
                |group: &hdf5::Group, name: &str, shape: Vec<usize>, values: &[u8]| -> Result<()> {
                    let ds = group
                        .new_dataset::<u8>()
                        .shape(shape)
                        .create(name)
                        .map_err(err)?;
                    ds.write_raw(values).map_err(err)
                };
            let write_f64 = |group: &hdf5::Group,
                             name: &str,
                             shape: Vec<usize>,
                             values: &[f64]|
             -> Result<()> {
                let ds = group
                    .new_dataset::<f64>()
                    .shape(shape)
                    .create(name)
                    .map_err(err)?;
                ds.write_raw(values).map_err(err)
            };
            write_u8(&obs, "agentview_rgb", vec![t, SIZE, SIZE, 3], &agent)?;
            write_u8(&obs, "eye_in_hand_rgb", vec![t, SIZE, SIZE, 3], &wrist)?;
            write_u8(&obs, "true_motion", vec![t, SIZE, SIZE], &motion)?;
            let states: Vec<[f32; 8]> = (0..t).map(|i| scene.state(i)).collect();
            let ee: Vec<f64> = states
                .iter()
                .flat_map(|s| s[..6].iter().map(|&v| f64::from(v)))
                .collect();
            let grip: Vec<f64> = states
                .iter()
                .flat_map(|s| s[6..].iter().map(|&v| f64::from(v)))
                .collect();
            write_f64(&obs, "ee_states", vec![t, 6], &ee)?;
            write_f64(&obs, "gripper_states", vec![t, 2], &grip)?;
            write_f64(&obs, "joint_states", vec![t, 7], &vec![0.0; t * 7])?;
            let actions: Vec<f64> = (0..t)
                .flat_map(|i| scene.action(i).map(f64::from))
                .collect();
            write_f64(&demo, "actions", vec![t, 7], &actions)?;
            let mut rewards = vec![0.0; t];
            rewards[t - 1] = 1.0;
            write_f64(&demo, "rewards", vec![t], &rewards)?;
            let mut dones = vec![0u8; t];
            dones[t - 1] = 1;
            write_u8(&demo, "dones", vec![t], &dones)?;
        }
        file.flush().map_err(err)?;
    }
    std::fs::rename(&temporary, path).map_err(|e| PipelineError::io(path, e))
}
