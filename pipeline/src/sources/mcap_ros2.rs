//! MCAP recordings of ROS 2 (messages in CDR, as `ros2 bag record -s mcap` writes them): one `.mcap`
//! file is one episode. A `topics.toml` beside the files says which topic plays which role:
//!
//! ```toml
//! fps = 10                        # the episode's frame rate: frames are taken at this rate
//! main_camera = "/camera/image"   # sensor_msgs/msg/Image (rgb8, bgr8, mono8) or CompressedImage (PNG, JPEG)
//! wrist_camera = "/wrist/image"   # optional, the same types
//! state = "/joint_states"         # sensor_msgs/msg/JointState: its positions
//! action = "/action"              # sensor_msgs/msg/JointState: its positions
//! instruction = "/instruction"    # std_msgs/msg/String (its first message), or instead:
//! # instruction_text = "pick up the red block"
//! ```
//!
//! Streams recorded at different rates are aligned by log time: frame k is at the first main-camera
//! message's time + k / fps (up to the last main-camera message), and every role takes its message
//! nearest that time. The MCAP reader (the `mcap` crate) checks chunk CRCs and decompresses zstd / lz4.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::image_frames::decode_frames;
use super::ros2_cdr;
use super::{EpisodeRef, Locator, Source};
use crate::episode::{CameraFrames, Episode, MAIN_CAMERA, WRIST_CAMERA};
use crate::error::{PipelineError, Result};

/// The topic map file in a directory of recordings.
pub const TOPICS_FILE: &str = "topics.toml";

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct Topics {
    fps: f32,
    main_camera: String,
    wrist_camera: Option<String>,
    state: String,
    action: String,
    instruction: Option<String>,
    instruction_text: Option<String>,
}

pub struct McapRos2 {
    root: PathBuf,
    files: Vec<PathBuf>,
    topics: Topics,
}

fn bad(path: &Path, episode: Option<&str>, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, episode, reason)
}

pub fn is_mcap(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "mcap")
}

impl McapRos2 {
    pub fn open(root: &Path) -> Result<Self> {
        let files = super::files_in(root, is_mcap, ".mcap")?;
        let map = root.join(TOPICS_FILE);
        let text = std::fs::read_to_string(&map).map_err(|e| {
            bad(
                &map,
                None,
                format!("MCAP recordings need a {TOPICS_FILE} mapping topics to roles (fps, main_camera, state, action, instruction): {e}"),
            )
        })?;
        let topics: Topics = toml::from_str(&text).map_err(|e| bad(&map, None, e.to_string()))?;
        if !(topics.fps.is_finite() && topics.fps > 0.0) {
            return Err(bad(
                &map,
                None,
                format!("fps must be positive, found {}", topics.fps),
            ));
        }
        if topics.instruction.is_some() == topics.instruction_text.is_some() {
            return Err(bad(
                &map,
                None,
                "give exactly one of instruction (a topic) and instruction_text",
            ));
        }
        Ok(McapRos2 {
            root: root.to_path_buf(),
            files,
            topics,
        })
    }
}

/// One topic's messages: (log time in ns, schema name, CDR bytes), in log-time order.
type Stream = Vec<(u64, String, Vec<u8>)>;

/// The message of `stream` whose log time is nearest `at` (`stream` is non-empty and sorted).
fn nearest(stream: &Stream, at: u64) -> &(u64, String, Vec<u8>) {
    let i = stream.partition_point(|m| m.0 < at);
    let after = stream.get(i);
    let before = i.checked_sub(1).and_then(|j| stream.get(j));
    match (before, after) {
        (Some(b), Some(a)) if at - b.0 <= a.0 - at => b,
        (_, Some(a)) => a,
        (Some(b), None) => b,
        (None, None) => unreachable!("streams are checked to be non-empty"),
    }
}

fn camera(
    stream: &Stream,
    times: &[u64],
    name: &str,
    path: &Path,
    key: &str,
) -> Result<CameraFrames> {
    let mut encoded = Vec::with_capacity(times.len());
    let mut raw: Option<(Vec<u8>, usize, usize)> = None;
    for &t in times {
        let (_, schema, data) = nearest(stream, t);
        let fail = |e: String| bad(path, Some(key), format!("{name} ({schema}): {e}"));
        match schema.as_str() {
            "sensor_msgs/msg/Image" => {
                let (rgb, h, w) = ros2_cdr::image(data).map_err(fail)?;
                let frames = raw.get_or_insert_with(|| (Vec::new(), h, w));
                if (frames.1, frames.2) != (h, w) {
                    return Err(bad(path, Some(key), format!("{name}: a {h}×{w} frame among {}×{} ones", frames.1, frames.2)));
                }
                frames.0.extend_from_slice(&rgb);
            }
            "sensor_msgs/msg/CompressedImage" => {
                encoded.push(ros2_cdr::compressed_image(data).map_err(fail)?);
            }
            other => return Err(bad(path, Some(key), format!("{name}: topic type {other} is not an image (sensor_msgs/msg/Image or CompressedImage)"))),
        }
    }
    match raw {
        Some(_) if !encoded.is_empty() => Err(bad(
            path,
            Some(key),
            format!("{name}: raw and compressed images mixed on one topic"),
        )),
        Some((pixels, height, width)) => Ok(CameraFrames {
            name: name.to_string(),
            height,
            width,
            pixels,
        }),
        None => decode_frames(&encoded, path, key, name),
    }
}

fn positions(
    stream: &Stream,
    times: &[u64],
    role: &str,
    path: &Path,
    key: &str,
) -> Result<(Vec<f32>, usize)> {
    let mut values = Vec::new();
    let mut dim = None;
    for &t in times {
        let (_, schema, data) = nearest(stream, t);
        if schema != "sensor_msgs/msg/JointState" {
            return Err(bad(
                path,
                Some(key),
                format!("{role}: topic type {schema} is not sensor_msgs/msg/JointState"),
            ));
        }
        let p = ros2_cdr::joint_positions(data)
            .map_err(|e| bad(path, Some(key), format!("{role}: {e}")))?;
        if *dim.get_or_insert(p.len()) != p.len() {
            return Err(bad(
                path,
                Some(key),
                format!(
                    "{role}: messages have {} and {} positions",
                    dim.unwrap_or(0),
                    p.len()
                ),
            ));
        }
        values.extend(p.iter().map(|&v| v as f32));
    }
    Ok((values, dim.unwrap_or(0)))
}

impl Source for McapRos2 {
    fn describe(&self) -> String {
        format!(
            "MCAP (ROS 2) recordings at {}, {} file(s), aligned to {} fps by log time",
            self.root.display(),
            self.files.len(),
            self.topics.fps
        )
    }

    fn episodes(&self) -> Result<Vec<EpisodeRef>> {
        Ok(self
            .files
            .iter()
            .map(|path| EpisodeRef {
                key: path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                path: path.clone(),
                locator: Locator::McapFile,
            })
            .collect())
    }

    fn load(&self, episode: &EpisodeRef, index: u32) -> Result<Episode> {
        let (path, key) = (&episode.path, episode.key.as_str());
        let t = &self.topics;
        let bytes = std::fs::read(path).map_err(|e| PipelineError::io(path, e))?;
        let mut wanted: Vec<&str> = vec![&t.main_camera, &t.state, &t.action];
        wanted.extend(t.wrist_camera.as_deref());
        wanted.extend(t.instruction.as_deref());
        let mut streams: std::collections::BTreeMap<String, Stream> = Default::default();
        let mut seen: std::collections::BTreeSet<String> = Default::default();
        let stream = mcap::MessageStream::new(&bytes)
            .map_err(|e| bad(path, None, format!("not a readable MCAP file: {e}")))?;
        for message in stream {
            let message =
                message.map_err(|e| bad(path, None, format!("corrupt MCAP data: {e}")))?;
            let topic = &message.channel.topic;
            seen.insert(topic.clone());
            if !wanted.contains(&topic.as_str()) {
                continue;
            }
            if message.channel.message_encoding != "cdr" {
                return Err(bad(
                    path,
                    None,
                    format!(
                        "topic {topic} is encoded as '{}'; only ROS 2 CDR is read",
                        message.channel.message_encoding
                    ),
                ));
            }
            let schema = message
                .channel
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            streams.entry(topic.clone()).or_default().push((
                message.log_time,
                schema,
                message.data.into_owned(),
            ));
        }
        for topic in &wanted {
            if streams.get(*topic).is_none_or(|s| s.is_empty()) {
                return Err(bad(
                    path,
                    None,
                    format!(
                        "no messages on topic {topic} (the recording has {:?})",
                        seen
                    ),
                ));
            }
        }
        for s in streams.values_mut() {
            s.sort_by_key(|m| m.0);
        }
        let main = &streams[t.main_camera.as_str()];
        let (start, end) = (main[0].0, main[main.len() - 1].0);
        let period = 1e9 / f64::from(t.fps);
        let frames = ((end - start) as f64 / period + 1e-6).floor() as usize + 1;
        let times: Vec<u64> = (0..frames)
            .map(|k| start + (k as f64 * period).round() as u64)
            .collect();
        let mut cameras = vec![camera(main, &times, MAIN_CAMERA, path, key)?];
        if let Some(wrist) = &t.wrist_camera {
            cameras.push(camera(
                &streams[wrist.as_str()],
                &times,
                WRIST_CAMERA,
                path,
                key,
            )?);
        }
        cameras.sort_by(|a, b| a.name.cmp(&b.name));
        let (state, state_dim) = positions(&streams[t.state.as_str()], &times, "state", path, key)?;
        let (actions, action_dim) =
            positions(&streams[t.action.as_str()], &times, "action", path, key)?;
        let instruction = match (&t.instruction, &t.instruction_text) {
            (Some(topic), _) => ros2_cdr::string(&streams[topic.as_str()][0].2)
                .map_err(|e| bad(path, Some(key), format!("instruction: {e}")))?,
            (None, Some(text)) => text.clone(),
            (None, None) => String::new(),
        };
        let episode = Episode {
            index,
            key: key.to_string(),
            source_path: path.clone(),
            task_index: 0,
            instruction,
            fps: t.fps,
            frames,
            cameras,
            actions,
            action_dim,
            state,
            state_dim,
            true_motion: None,
        };
        crate::validate::validate_episode(&episode)?;
        Ok(episode)
    }
}
