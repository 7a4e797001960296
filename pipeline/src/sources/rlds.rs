//! RLDS datasets as TFDS writes them (OpenVLA's `modified_libero_rlds`): a directory of TFRecord files
//! (`*.tfrecord-00000-of-000NN`) where every record is one episode, a `tf.train.Example` whose `steps/…`
//! features hold all its steps: `steps/observation/image` and `steps/observation/wrist_image` (encoded
//! JPEG or PNG per step), `steps/observation/state`, `steps/action` (flattened, steps × dim),
//! `steps/language_instruction` (per step), `steps/is_first` / `steps/is_last`.
//!
//! RLDS records no frame rate; episodes get [`RLDS_FPS`] (LIBERO's 20 Hz control rate) unless `--fps`
//! says otherwise, and no task index (0, as for HDF5). Frames are stored upright. Streams are the
//! `steps/…` features by their full names; the first record says which there are.

use std::path::{Path, PathBuf};

use super::image_frames::decode_frames;
use super::tfrecord;
use super::{Defaults, EpisodeRef, Loaded, Locator, Offered, Request, Role, Source, Vector};
use crate::error::{PipelineError, Result};
use deltavla_formats::tf_example::{self, Values};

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
            "RLDS (TFRecord) dataset at {}, {} file(s) (TFRecord framing and tf.train.Example decoded by deltavla, JPEG/PNG by the image crate)",
            self.root.display(),
            self.files.len()
        )
    }

    fn offered(&self) -> Result<Offered> {
        let path = &self.files[0];
        let first = tfrecord::index(path)?
            .first()
            .copied()
            .ok_or_else(|| bad(path, None, "the file holds no records"))?;
        let data = tfrecord::read(path, first, 0)?;
        let example = tf_example::decode(&data).map_err(|e| {
            bad(
                path,
                None,
                format!("record 0 is not a tf.train.Example: {e}"),
            )
        })?;
        let mut offered = Offered::default();
        for (name, values) in &example {
            let Some(step) = name.strip_prefix("steps/") else {
                continue;
            };
            match values {
                Values::Bytes(_) if step.starts_with("observation/") => {
                    offered.cameras.push(name.clone())
                }
                Values::Bytes(_) => offered.texts.push(name.clone()),
                Values::Floats(_) => offered.vectors.push(name.clone()),
                Values::Ints(_) => {}
            }
        }
        Ok(offered)
    }

    fn defaults(&self) -> Defaults {
        vec![
            (Role::MainCamera, vec![MAIN_IMAGE.into()]),
            (Role::WristCamera, vec![WRIST_IMAGE.into()]),
            (Role::State, vec![STATE.into()]),
            (Role::Action, vec![ACTION.into()]),
            (Role::Instruction, vec![INSTRUCTION.into()]),
        ]
    }

    fn episodes(&self, _request: &Request) -> Result<Vec<EpisodeRef>> {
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

    fn load(&self, episode: &EpisodeRef, request: &Request) -> Result<Loaded> {
        let (path, key) = (&episode.path, episode.key.as_str());
        let Locator::TfRecord { record, offset } = episode.locator else {
            return Err(bad(path, Some(key), "not a TFRecord locator"));
        };
        // The driver names the episode in errors about its file.
        let data = tfrecord::read(path, offset, record)?;
        let example = tf_example::decode(&data)
            .map_err(|e| bad(path, Some(key), format!("not a tf.train.Example: {e}")))?;
        let main = &request.roles.main_camera;
        let steps = bytes(&example, main, path, key)?.len();
        if steps == 0 {
            return Err(bad(path, Some(key), "the episode has no steps"));
        }
        let mut cameras = Vec::new();
        for (role, name) in request.cameras() {
            let encoded = bytes(&example, name, path, key)?;
            if encoded.len() != steps {
                return Err(bad(
                    path,
                    Some(key),
                    format!("{name} has {} steps, {main} {steps}", encoded.len()),
                ));
            }
            cameras.push(decode_frames(encoded, path, key, role)?);
        }
        let mut vectors = Vec::new();
        for name in request.vector_names() {
            let (values, dim) = rows(&example, name, steps, path, key)?;
            vectors.push(Vector {
                name: name.to_string(),
                values,
                dim,
            });
        }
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
        let instruction = match &request.roles.instruction {
            Some(name) => {
                let texts = bytes(&example, name, path, key)?;
                let first = texts
                    .first()
                    .map(|t| String::from_utf8_lossy(t).into_owned())
                    .unwrap_or_default();
                if texts.iter().any(|t| t.as_slice() != first.as_bytes()) {
                    return Err(bad(
                        path,
                        Some(key),
                        "the language instruction changes within the episode",
                    ));
                }
                Some(first)
            }
            None => None,
        };
        Ok(Loaded {
            fps: RLDS_FPS,
            task_index: 0,
            instruction,
            cameras,
            vectors,
            true_motion: None,
        })
    }
}
