//! MCAP recordings (ROS 2 bags as `ros2 bag record -s mcap` writes them, and Foxglove SDK recordings): a
//! directory of `.mcap` files. Which topic plays which role comes from `--role ROLE=TOPIC`, else from a
//! `topics.toml` beside the files:
//!
//! ```toml
//! fps = 10                        # the frame rate episodes are sampled at (or --fps)
//! main_camera = "/camera/image"   # an image topic (types below)
//! wrist_camera = "/wrist/image"   # optional
//! state = "/joint_states"         # a joint-state topic: its positions
//! action = "/action"              # the same types
//! instruction = "/instruction"    # std_msgs/msg/String, or instead:
//! # instruction_text = "pick up the red block"
//! # episode_marker = "/episode"   # optional: every message on it starts an episode
//! ```
//!
//! Messages read: ROS 2 CDR `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8, mono8),
//! `sensor_msgs/msg/CompressedImage` (PNG, JPEG), `sensor_msgs/msg/JointState` (positions) and
//! `std_msgs/msg/String`; Foxglove protobuf `foxglove.RawImage`, `foxglove.CompressedImage` and
//! `foxglove.JointStates` (each joint's position).
//!
//! One recording is one episode, or, with an episode marker, each marker message starts one that runs to
//! the next marker (messages before the first marker belong to none). Within an episode, streams at
//! different rates are aligned by log time: frame k is at the episode's first main-camera message + k /
//! fps (up to its last main-camera message), and every role takes its message nearest that time. The
//! instruction is the episode's first instruction message, or the last one before it. Chunks are read
//! through the summary's chunk index when there is one (only chunks overlapping the episode and holding
//! its topics are decompressed), else the file is read front to back; chunk CRCs are checked and zstd /
//! lz4 decompressed by the `mcap` crate.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{Read, Seek};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::image_frames::decode_frames;
use super::{Defaults, EpisodeRef, Loaded, Locator, Offered, Request, Role, Source, Vector};
use crate::episode::CameraFrames;
use crate::error::{PipelineError, Result};
use deltavla_formats::{foxglove, mcap_records, ros2_cdr};

/// The topic map file in a directory of recordings.
pub const TOPICS_FILE: &str = "topics.toml";

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct Topics {
    fps: Option<f32>,
    main_camera: Option<String>,
    wrist_camera: Option<String>,
    state: Option<String>,
    action: Option<String>,
    instruction: Option<String>,
    instruction_text: Option<String>,
    episode_marker: Option<String>,
}

pub struct McapRecordings {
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

/// How a topic's messages are decoded, from its (message encoding, schema name).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Message {
    RosImage,
    RosCompressedImage,
    RosJointState,
    RosString,
    FoxgloveRawImage,
    FoxgloveCompressedImage,
    FoxgloveJointStates,
}

impl Message {
    fn of(encoding: &str, schema: &str) -> Option<Message> {
        Some(match (encoding, schema) {
            ("cdr", "sensor_msgs/msg/Image") => Message::RosImage,
            ("cdr", "sensor_msgs/msg/CompressedImage") => Message::RosCompressedImage,
            ("cdr", "sensor_msgs/msg/JointState") => Message::RosJointState,
            ("cdr", "std_msgs/msg/String") => Message::RosString,
            ("protobuf", "foxglove.RawImage") => Message::FoxgloveRawImage,
            ("protobuf", "foxglove.CompressedImage") => Message::FoxgloveCompressedImage,
            ("protobuf", "foxglove.JointStates") => Message::FoxgloveJointStates,
            _ => return None,
        })
    }

    fn is_camera(self) -> bool {
        matches!(
            self,
            Message::RosImage
                | Message::RosCompressedImage
                | Message::FoxgloveRawImage
                | Message::FoxgloveCompressedImage
        )
    }
}

const READ_TYPES: &str = "sensor_msgs/msg/Image, CompressedImage, JointState, std_msgs/msg/String (CDR); foxglove.RawImage, CompressedImage, JointStates (protobuf)";

impl McapRecordings {
    pub fn open(root: &Path) -> Result<Self> {
        let files = super::files_in(root, is_mcap, ".mcap")?;
        let map = root.join(TOPICS_FILE);
        let topics: Topics = if map.is_file() {
            let text = std::fs::read_to_string(&map).map_err(|e| PipelineError::io(&map, e))?;
            toml::from_str(&text).map_err(|e| bad(&map, None, e.to_string()))?
        } else {
            Topics::default()
        };
        if let Some(fps) = topics.fps {
            if !(fps.is_finite() && fps > 0.0) {
                return Err(bad(
                    &map,
                    None,
                    format!("fps must be positive, found {fps}"),
                ));
            }
        }
        if topics.instruction.is_some() && topics.instruction_text.is_some() {
            return Err(bad(
                &map,
                None,
                "give one of instruction (a topic) and instruction_text, not both",
            ));
        }
        Ok(McapRecordings {
            root: root.to_path_buf(),
            files,
            topics,
        })
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| PipelineError::io(path, e))
}

/// The file's summary section (channels, chunk index), read from the end of the file without reading
/// the rest; `None` when the file has none.
fn summary(path: &Path) -> Result<Option<mcap::Summary>> {
    use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    let mut file = std::fs::File::open(path).map_err(|e| PipelineError::io(path, e))?;
    let size = file
        .metadata()
        .map_err(|e| PipelineError::io(path, e))?
        .len();
    let mut reader =
        SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(size));
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| bad(path, None, format!("not a readable MCAP file: {e}")))? {
            SummaryReadEvent::ReadRequest(n) => {
                let read = file
                    .read(reader.insert(n))
                    .map_err(|e| PipelineError::io(path, e))?;
                reader.notify_read(read);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let at = file.seek(to).map_err(|e| PipelineError::io(path, e))?;
                reader.notify_seeked(at);
            }
        }
    }
    Ok(reader.finish())
}

/// One message as the reader keeps it.
struct Logged {
    log_time: u64,
    kind: Option<Message>,
    type_name: String,
    data: Vec<u8>,
}

/// Per topic, its messages in log-time order.
type Streams = BTreeMap<String, Vec<Logged>>;

/// Every message on `topics` logged in `[from, to)`, per topic, in log-time order; and every topic the
/// file has. With a chunk index, only the chunks overlapping the span and holding one of the topics are
/// read from the file (so memory holds one chunk, not the recording); without one, the whole file is
/// read front to back. Chunk CRCs are checked either way.
fn messages_in(
    path: &Path,
    key: Option<&str>,
    topics: &BTreeSet<&str>,
    from: u64,
    to: Option<u64>,
) -> Result<(Streams, BTreeSet<String>)> {
    guard(path, key, || {
        messages_in_unguarded(path, key, topics, from, to)
    })
}

/// The mcap crate panics on some corrupt records (found by fuzzing: an attachment shorter than its own
/// fields): such a panic is this file's bad-input error, not a crash.
fn guard<T>(path: &Path, key: Option<&str>, read: impl FnOnce() -> Result<T>) -> Result<T> {
    deltavla_core::foreign::guarded(read).unwrap_or_else(|panic| {
        Err(bad(
            path,
            key,
            format!("corrupt MCAP data (the MCAP reader failed: {panic})"),
        ))
    })
}

fn messages_in_unguarded(
    path: &Path,
    key: Option<&str>,
    topics: &BTreeSet<&str>,
    from: u64,
    to: Option<u64>,
) -> Result<(Streams, BTreeSet<String>)> {
    let inside = |t: u64| t >= from && to.is_none_or(|end| t < end);
    let fail = |reason: String| bad(path, key, reason);
    let mut streams = Streams::new();
    let mut seen = BTreeSet::new();
    let mut keep = |channel: &mcap::Channel<'_>, log_time: u64, data: &[u8]| {
        seen.insert(channel.topic.clone());
        if topics.contains(channel.topic.as_str()) && inside(log_time) {
            let type_name = channel
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            streams
                .entry(channel.topic.clone())
                .or_default()
                .push(Logged {
                    log_time,
                    kind: Message::of(&channel.message_encoding, &type_name),
                    type_name: format!("{type_name} ({})", channel.message_encoding),
                    data: data.to_vec(),
                });
        }
    };
    match summary(path)? {
        Some(summary) if !summary.chunk_indexes.is_empty() => {
            let wanted: BTreeSet<u16> = summary
                .channels
                .values()
                .filter(|c| topics.contains(c.topic.as_str()))
                .map(|c| c.id)
                .collect();
            let mut file = std::fs::File::open(path).map_err(|e| PipelineError::io(path, e))?;
            let size = file
                .metadata()
                .map_err(|e| PipelineError::io(path, e))?
                .len();
            let mut record = Vec::new();
            for index in &summary.chunk_indexes {
                let overlaps = index.message_end_time >= from
                    && to.is_none_or(|end| index.message_start_time < end);
                let holds = index.message_index_offsets.is_empty()
                    || index
                        .message_index_offsets
                        .keys()
                        .any(|c| wanted.contains(c));
                if !(overlaps && holds) {
                    continue;
                }
                let (offset, length) = mcap_records::chunk_range(index, size).map_err(fail)?;
                record.resize(length, 0);
                file.seek(std::io::SeekFrom::Start(offset))
                    .and_then(|_| file.read_exact(&mut record))
                    .map_err(|e| PipelineError::io(path, e))?;
                mcap_records::chunk_messages(
                    &record,
                    |id| summary.channels.get(&id).cloned(),
                    &mut keep,
                )
                .map_err(fail)?;
            }
            seen.extend(summary.channels.values().map(|c| c.topic.clone()));
        }
        _ => {
            let bytes = read_file(path)?;
            mcap_records::walk(&bytes, &mut keep).map_err(fail)?;
        }
    }
    for stream in streams.values_mut() {
        stream.sort_by_key(|m| m.log_time);
    }
    Ok((streams, seen))
}

/// The message of `stream` whose log time is nearest `at` (`stream` is non-empty and sorted; a tie goes
/// to the earlier one).
fn nearest(stream: &[Logged], at: u64) -> &Logged {
    let i = stream.partition_point(|m| m.log_time < at);
    match (i.checked_sub(1).map(|j| &stream[j]), stream.get(i)) {
        (Some(b), Some(a)) if at - b.log_time <= a.log_time - at => b,
        (_, Some(a)) => a,
        (Some(b), None) => b,
        (None, None) => &stream[0],
    }
}

fn camera(
    stream: &[Logged],
    times: &[u64],
    role: &str,
    path: &Path,
    key: &str,
) -> Result<CameraFrames> {
    let mut encoded = Vec::with_capacity(times.len());
    let mut raw: Option<(Vec<u8>, usize, usize)> = None;
    for &t in times {
        let m = nearest(stream, t);
        let fail = |e: String| bad(path, Some(key), format!("{role} ({}): {e}", m.type_name));
        let decoded = match m.kind {
            Some(Message::RosImage) => Some(ros2_cdr::image(&m.data).map_err(fail)?),
            Some(Message::FoxgloveRawImage) => Some(foxglove::raw_image(&m.data).map_err(fail)?),
            Some(Message::RosCompressedImage) => {
                encoded.push(ros2_cdr::compressed_image(&m.data).map_err(fail)?);
                None
            }
            Some(Message::FoxgloveCompressedImage) => {
                encoded.push(foxglove::compressed_image(&m.data).map_err(fail)?);
                None
            }
            _ => return Err(fail(format!("not an image type (read: {READ_TYPES})"))),
        };
        if let Some((rgb, h, w)) = decoded {
            let frames = raw.get_or_insert_with(|| (Vec::new(), h, w));
            if (frames.1, frames.2) != (h, w) {
                return Err(fail(format!(
                    "a {h}×{w} frame among {}×{} ones",
                    frames.1, frames.2
                )));
            }
            frames.0.extend_from_slice(&rgb);
        }
    }
    match raw {
        Some(_) if !encoded.is_empty() => Err(bad(
            path,
            Some(key),
            format!("{role}: raw and compressed images mixed on one topic"),
        )),
        Some((pixels, height, width)) => Ok(CameraFrames {
            name: role.to_string(),
            height,
            width,
            pixels,
        }),
        None => decode_frames(&encoded, path, key, role),
    }
}

fn positions(
    stream: &[Logged],
    times: &[u64],
    topic: &str,
    path: &Path,
    key: &str,
) -> Result<Vector> {
    let mut values = Vec::new();
    let mut dim = None;
    for &t in times {
        let m = nearest(stream, t);
        let fail = |e: String| bad(path, Some(key), format!("{topic} ({}): {e}", m.type_name));
        let p = match m.kind {
            Some(Message::RosJointState) => ros2_cdr::joint_positions(&m.data).map_err(fail)?,
            Some(Message::FoxgloveJointStates) => {
                foxglove::joint_positions(&m.data).map_err(fail)?
            }
            _ => return Err(fail(format!("not a joint-state type (read: {READ_TYPES})"))),
        };
        let first = *dim.get_or_insert(p.len());
        if first != p.len() {
            return Err(fail(format!(
                "messages have {first} and {} positions",
                p.len()
            )));
        }
        values.extend(p.iter().map(|&v| v as f32));
    }
    Ok(Vector {
        name: topic.to_string(),
        values,
        dim: dim.unwrap_or(0),
    })
}

/// A channel's topic and how its messages decode.
fn kind_of(channel: &mcap::Channel<'_>) -> (String, Option<Message>) {
    let schema = channel
        .schema
        .as_ref()
        .map(|s| s.name.as_str())
        .unwrap_or("");
    (
        channel.topic.clone(),
        Message::of(&channel.message_encoding, schema),
    )
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Every topic of the file and how its messages decode: from the summary, or from a front-to-back read
/// when there is none.
fn channels_of(path: &Path) -> Result<BTreeMap<String, Option<Message>>> {
    Ok(match summary(path)? {
        Some(summary) => summary.channels.values().map(|c| kind_of(c)).collect(),
        None => {
            let bytes = read_file(path)?;
            let mut channels = BTreeMap::new();
            mcap_records::walk(&bytes, |channel, _, _| {
                let (topic, kind) = kind_of(channel);
                channels.insert(topic, kind);
            })
            .map_err(|e| bad(path, None, e))?;
            channels
        }
    })
}

impl Source for McapRecordings {
    fn describe(&self) -> String {
        format!(
            "MCAP recordings at {}, {} file(s) (read by the mcap crate; ROS 2 CDR and Foxglove protobuf messages decoded by deltavla, PNG/JPEG by the image crate), streams aligned by log time",
            self.root.display(),
            self.files.len(),
        )
    }

    fn offered(&self) -> Result<Offered> {
        // The first recording's channels stand for all; a later one lacking a topic fails its load.
        let path = &self.files[0];
        let channels = guard(path, None, || channels_of(path))?;
        let mut offered = Offered::default();
        for (topic, kind) in channels {
            match kind {
                Some(k) if k.is_camera() => offered.cameras.push(topic.clone()),
                Some(Message::RosJointState | Message::FoxgloveJointStates) => {
                    offered.vectors.push(topic.clone())
                }
                Some(Message::RosString) => offered.texts.push(topic.clone()),
                _ => {}
            }
            offered.markers.push(topic);
        }
        for list in [
            &mut offered.cameras,
            &mut offered.vectors,
            &mut offered.texts,
            &mut offered.markers,
        ] {
            list.sort();
        }
        Ok(offered)
    }

    fn defaults(&self) -> Defaults {
        let t = &self.topics;
        [
            (Role::MainCamera, &t.main_camera),
            (Role::WristCamera, &t.wrist_camera),
            (Role::State, &t.state),
            (Role::Action, &t.action),
            (Role::Instruction, &t.instruction),
            (Role::EpisodeMarker, &t.episode_marker),
        ]
        .into_iter()
        .map(|(role, topic)| (role, topic.iter().cloned().collect()))
        .collect()
    }

    fn fixed_instruction(&self) -> Option<String> {
        self.topics.instruction_text.clone()
    }

    fn episodes(&self, request: &Request) -> Result<Vec<EpisodeRef>> {
        if request.fps.or(self.topics.fps).is_none() {
            return Err(bad(
                &self.root.join(TOPICS_FILE),
                None,
                "MCAP recordings are sampled at a frame rate: set fps in topics.toml or give --fps",
            ));
        }
        let mut refs = Vec::new();
        for path in &self.files {
            let name = file_name(path);
            let Some(marker) = &request.roles.episode_marker else {
                refs.push(EpisodeRef {
                    key: name,
                    path: path.clone(),
                    locator: Locator::McapSpan {
                        from_ns: 0,
                        to_ns: None,
                    },
                });
                continue;
            };
            let (streams, _) =
                messages_in(path, None, &BTreeSet::from([marker.as_str()]), 0, None)?;
            let mut starts: Vec<u64> = streams
                .get(marker.as_str())
                .map(|s| s.iter().map(|m| m.log_time).collect())
                .unwrap_or_default();
            starts.dedup();
            if starts.is_empty() {
                return Err(bad(
                    path,
                    None,
                    format!("no messages on the episode marker topic {marker}"),
                ));
            }
            for (i, &from_ns) in starts.iter().enumerate() {
                refs.push(EpisodeRef {
                    key: format!("{name}#episode_{i}"),
                    path: path.clone(),
                    locator: Locator::McapSpan {
                        from_ns,
                        to_ns: starts.get(i + 1).copied(),
                    },
                });
            }
        }
        Ok(refs)
    }

    fn load(&self, episode: &EpisodeRef, request: &Request) -> Result<Loaded> {
        let (path, key) = (&episode.path, episode.key.as_str());
        let Locator::McapSpan { from_ns, to_ns } = episode.locator else {
            return Err(bad(path, Some(key), "not an MCAP span locator"));
        };
        let roles = &request.roles;
        let fps = request.fps.or(self.topics.fps).unwrap_or(0.0);
        let mut wanted: BTreeSet<&str> = request.cameras().into_iter().map(|(_, t)| t).collect();
        wanted.extend(request.vector_names());
        wanted.extend(roles.instruction.as_deref());
        let (mut streams, seen) = messages_in(path, Some(key), &wanted, from_ns, to_ns)?;
        if let Some(topic) = &roles.instruction {
            if !streams.contains_key(topic) && from_ns > 0 {
                // Recorded once for many episodes: the last instruction before this one.
                let only = BTreeSet::from([topic.as_str()]);
                let (mut earlier, _) = messages_in(path, Some(key), &only, 0, Some(from_ns))?;
                if let Some(last) = earlier.get_mut(topic.as_str()).and_then(|s| s.pop()) {
                    streams.insert(topic.clone(), vec![last]);
                }
            }
        }
        for topic in &wanted {
            if streams.get(*topic).is_none_or(|s| s.is_empty()) {
                return Err(bad(
                    path,
                    Some(key),
                    format!(
                        "no messages on topic {topic} in this episode (the recording has {seen:?})"
                    ),
                ));
            }
        }
        let main = &streams[roles.main_camera.as_str()];
        let (start, end) = (main[0].log_time, main[main.len() - 1].log_time);
        let period = 1e9 / f64::from(fps);
        let frames = ((end - start) as f64 / period + 1e-6).floor() as usize + 1;
        let times: Vec<u64> = (0..frames)
            .map(|k| start + (k as f64 * period).round() as u64)
            .collect();
        let mut cameras = Vec::new();
        for (role, topic) in request.cameras() {
            cameras.push(camera(&streams[topic], &times, role, path, key)?);
        }
        let mut vectors = Vec::new();
        for topic in request.vector_names() {
            vectors.push(positions(&streams[topic], &times, topic, path, key)?);
        }
        let instruction = match &roles.instruction {
            Some(topic) => {
                let m = &streams[topic.as_str()][0];
                if m.kind != Some(Message::RosString) {
                    return Err(bad(
                        path,
                        Some(key),
                        format!(
                            "instruction topic {topic} is {}, not std_msgs/msg/String",
                            m.type_name
                        ),
                    ));
                }
                Some(
                    ros2_cdr::string(&m.data)
                        .map_err(|e| bad(path, Some(key), format!("instruction: {e}")))?,
                )
            }
            None => None,
        };
        Ok(Loaded {
            fps,
            task_index: 0,
            instruction,
            cameras,
            vectors,
            true_motion: None,
        })
    }
}
