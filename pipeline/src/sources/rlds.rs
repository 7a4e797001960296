//! RLDS datasets as TFDS writes them (OpenVLA's `modified_libero_rlds`): a directory of TFRecord files
//! (`*.tfrecord-00000-of-000NN`) where every record is one episode, a `tf.train.Example` whose `steps/…`
//! features hold all its steps: `steps/observation/image` and `steps/observation/wrist_image` (encoded
//! JPEG or PNG per step), `steps/observation/state`, `steps/action` (flattened, steps × dim),
//! `steps/language_instruction` (per step), `steps/is_first` / `steps/is_last`.
//!
//! RLDS records no frame rate; episodes get [`RLDS_FPS`] (LIBERO's 20 Hz control rate) and no task index
//! (0, as for HDF5). Frames are stored upright, so nothing is rotated.

use std::path::{Path, PathBuf};

use super::image_frames::decode_frames;
use super::tf_example::{self, Values};
use super::tfrecord;
use super::{EpisodeRef, Locator, Source};
use crate::episode::{Episode, MAIN_CAMERA, WRIST_CAMERA};
use crate::error::{PipelineError, Result};

/// The frame rate given to RLDS episodes (LIBERO's control rate; RLDS itself records none).
pub const RLDS_FPS: f32 = 20.0;

const MAIN_IMAGE: &str = "steps/observation/image";
const WRIST_IMAGE: &str = "steps/observation/wrist_image";
const STATE: &str = "steps/observation/state";
const ACTION: &str = "steps/action";
const INSTRUCTION: &str = "steps/language_instruction";
const IS_FIRST: &str = "steps/is_first";
const IS_LAST: &str = "steps/is_last";

pub struct Rlds {
    root: PathBuf,
    files: Vec<PathBuf>,
}

fn bad(path: &Path, episode: Option<&str>, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, episode, reason)
}

/// Whether a file name is a TFRecord shard (`name.tfrecord`, `name.tfrecord-00000-of-00016`).
pub fn is_tfrecord(path: &Path) -> bool {
    path.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.contains(".tfrecord"))
}

impl Rlds {
    pub fn open(root: &Path) -> Result<Self> {
        let files = super::files_in(root, is_tfrecord, ".tfrecord")?;
        Ok(Rlds {
            root: root.to_path_buf(),
            files,
        })
    }
}

fn bytes<'a>(
    example: &'a tf_example::Example,
    name: &str,
    path: &Path,
    key: &str,
) -> Result<&'a [Vec<u8>]> {
    match example.get(name) {
        Some(Values::Bytes(v)) => Ok(v),
        Some(_) => Err(bad(
            path,
            Some(key),
            format!("{name} is not a bytes feature"),
        )),
        None => Err(bad(path, Some(key), format!("no {name} feature"))),
    }
}

fn floats<'a>(
    example: &'a tf_example::Example,
    name: &str,
    path: &Path,
    key: &str,
) -> Result<&'a [f32]> {
    match example.get(name) {
        Some(Values::Floats(v)) => Ok(v),
        Some(_) => Err(bad(
            path,
            Some(key),
            format!("{name} is not a float feature"),
        )),
        None => Err(bad(path, Some(key), format!("no {name} feature"))),
    }
}

/// A flattened `steps × dim` float feature, checked to be whole rows.
fn rows(
    example: &tf_example::Example,
    name: &str,
    steps: usize,
    path: &Path,
    key: &str,
) -> Result<(Vec<f32>, usize)> {
    let values = floats(example, name, path, key)?;
    if steps == 0 || values.len() % steps != 0 {
        return Err(bad(
            path,
            Some(key),
            format!(
                "{name} has {} values, not a whole number per step for {steps} steps",
                values.len()
            ),
        ));
    }
    Ok((values.to_vec(), values.len() / steps))
}

impl Source for Rlds {
    fn describe(&self) -> String {
        format!(
            "RLDS (TFRecord) dataset at {}, {} file(s)",
            self.root.display(),
            self.files.len()
        )
    }

    fn episodes(&self) -> Result<Vec<EpisodeRef>> {
        let mut refs = Vec::new();
        for path in &self.files {
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            for (record, offset) in tfrecord::index(path)?.into_iter().enumerate() {
                refs.push(EpisodeRef {
                    key: format!("{name}#{record}"),
                    path: path.clone(),
                    locator: Locator::TfRecord { record, offset },
                });
            }
        }
        Ok(refs)
    }

    fn load(&self, episode: &EpisodeRef, index: u32) -> Result<Episode> {
        let (path, key) = (&episode.path, episode.key.as_str());
        let Locator::TfRecord { record, offset } = episode.locator else {
            return Err(bad(path, Some(key), "not a TFRecord locator"));
        };
        // The driver names the episode in errors about its file.
        let data = tfrecord::read(path, offset, record)?;
        let example = tf_example::decode(&data)
            .map_err(|e| bad(path, Some(key), format!("not a tf.train.Example: {e}")))?;
        let main = bytes(&example, MAIN_IMAGE, path, key)?;
        let steps = main.len();
        if steps == 0 {
            return Err(bad(path, Some(key), "the episode has no steps"));
        }
        let mut cameras = vec![decode_frames(main, path, key, MAIN_CAMERA)?];
        if example.contains_key(WRIST_IMAGE) {
            let wrist = bytes(&example, WRIST_IMAGE, path, key)?;
            if wrist.len() != steps {
                return Err(bad(
                    path,
                    Some(key),
                    format!(
                        "{WRIST_IMAGE} has {} steps, {MAIN_IMAGE} {steps}",
                        wrist.len()
                    ),
                ));
            }
            cameras.push(decode_frames(wrist, path, key, WRIST_CAMERA)?);
        }
        cameras.sort_by(|a, b| a.name.cmp(&b.name));
        let (state, state_dim) = rows(&example, STATE, steps, path, key)?;
        let (actions, action_dim) = rows(&example, ACTION, steps, path, key)?;
        for flag in [IS_FIRST, IS_LAST] {
            if let Some(Values::Ints(values)) = example.get(flag) {
                let expected = |i: usize| {
                    i64::from(if flag == IS_FIRST {
                        i == 0
                    } else {
                        i + 1 == steps
                    })
                };
                if values.len() != steps || (0..steps).any(|i| values[i] != expected(i)) {
                    return Err(bad(
                        path,
                        Some(key),
                        format!("{flag} does not mark exactly the episode's {} step: the record is not one whole episode", if flag == IS_FIRST { "first" } else { "last" }),
                    ));
                }
            }
        }
        let texts = bytes(&example, INSTRUCTION, path, key)?;
        let instruction = texts
            .first()
            .map(|t| String::from_utf8_lossy(t).into_owned())
            .unwrap_or_default();
        if texts.iter().any(|t| t.as_slice() != instruction.as_bytes()) {
            return Err(bad(
                path,
                Some(key),
                "the language instruction changes within the episode",
            ));
        }
        let episode = Episode {
            index,
            key: key.to_string(),
            source_path: path.clone(),
            task_index: 0,
            instruction,
            fps: RLDS_FPS,
            frames: steps,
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
