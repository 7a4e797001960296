//! The driver's half of the `Source` contract, the same for every format: pick the format, resolve the
//! roles once, then build each episode from what the source read — vectors joined into state and action,
//! frames turned upright, `--instruction` applied — and validate it.

use std::path::Path;

use super::roles::{self, Role, RoleChoices, Roles};
use super::{EpisodeRef, Loaded, Request, Source, Vector, FORMATS};
use crate::episode::{Episode, MAIN_CAMERA};
use crate::error::{PipelineError, Result};
use crate::orientation::{rotate_180, rotate_180_plane};

/// A source opened in one format with its roles resolved.
pub struct Opened {
    /// The format's name in `FORMATS`.
    pub format: &'static str,
    source: Box<dyn Source>,
    request: Request,
    instruction: Option<String>,
    /// Frames are turned 180° on ingest (the format stores them so, or `--rotate-180`, not both).
    rotate: bool,
}

/// Opens `path` in the format named `format` (`None` or `"auto"`: the first format whose probe accepts
/// it) and resolves its roles from `choices` and the format's defaults.
pub fn open_as(path: &Path, format: Option<&str>, choices: &RoleChoices) -> Result<Opened> {
    let names = || {
        FORMATS
            .iter()
            .map(|f| f.name)
            .collect::<Vec<_>>()
            .join(", ")
    };
    let chosen = match format.filter(|f| *f != "auto") {
        Some(name) => FORMATS.iter().find(|f| f.name == name).ok_or_else(|| {
            PipelineError::input(
                path,
                None,
                format!("unknown --format '{name}' (known: auto, {})", names()),
            )
        })?,
        None => FORMATS.iter().find(|f| (f.probe)(path)).ok_or_else(|| {
            PipelineError::input(
                path,
                None,
                format!(
                    "not a dataset of any known format ({}); expected a LeRobot directory (with meta/info.json), LIBERO .hdf5 files, .mcap recordings or .tfrecord files",
                    names()
                ),
            )
        })?,
    };
    let source = (chosen.open)(path)?;
    if let Some(fps) = choices.fps {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(PipelineError::input(
                path,
                None,
                format!("--fps must be positive, found {fps}"),
            ));
        }
    }
    let mut choices = choices.clone();
    let names_instruction = choices.names.iter().any(|(r, _)| *r == Role::Instruction);
    if choices.instruction.is_none() && !names_instruction {
        choices.instruction = source.fixed_instruction();
    }
    let roles = roles::resolve(&source.offered()?, &source.defaults(), &choices)
        .map_err(|reason| PipelineError::input(path, None, reason))?;
    Ok(Opened {
        format: chosen.name,
        rotate: source.stored_upside_down() != choices.rotate_180,
        source,
        request: Request {
            roles,
            fps: choices.fps,
        },
        instruction: choices.instruction,
    })
}

/// Opens `path` as whatever format it is, with the format's default roles.
pub fn open(path: &Path) -> Result<Opened> {
    open_as(path, None, &RoleChoices::default())
}

impl Opened {
    pub fn describe(&self) -> String {
        self.source.describe()
    }

    pub fn roles(&self) -> &Roles {
        &self.request.roles
    }

    pub fn episodes(&self) -> Result<Vec<EpisodeRef>> {
        self.source.episodes(&self.request)
    }

    /// Reads episode `episode` and builds it as the shards' episode `index`.
    pub fn load(&self, episode: &EpisodeRef, index: u32) -> Result<Episode> {
        let loaded = self.source.load(episode, &self.request)?;
        let built = self.build(episode, index, loaded)?;
        crate::validate::validate_episode(&built)?;
        Ok(built)
    }

    fn build(&self, r: &EpisodeRef, index: u32, loaded: Loaded) -> Result<Episode> {
        let fail = |reason: String| PipelineError::input(&r.path, Some(&r.key), reason);
        let roles = &self.request.roles;
        let (actions, action_dim, frames) = join(&loaded.vectors, &roles.action).map_err(fail)?;
        let (state, state_dim, state_rows) = join(&loaded.vectors, &roles.state).map_err(fail)?;
        if state_rows != frames {
            return Err(fail(format!(
                "state ({}) has {state_rows} rows, action ({}) {frames}",
                roles.state.join("+"),
                roles.action.join("+")
            )));
        }
        let mut cameras = loaded.cameras;
        cameras.sort_by(|a, b| a.name.cmp(&b.name));
        let mut true_motion = loaded.true_motion;
        if self.rotate {
            for camera in &mut cameras {
                rotate_180(&mut camera.pixels, camera.height, camera.width);
            }
            if let (Some(mask), Some(main)) = (
                &mut true_motion,
                cameras.iter().find(|c| c.name == MAIN_CAMERA),
            ) {
                rotate_180_plane(mask, main.height, main.width);
            }
        }
        let instruction = match (&self.instruction, loaded.instruction) {
            (Some(text), _) => text.clone(),
            (None, Some(text)) => text,
            (None, None) => return Err(fail("no instruction was read".into())),
        };
        Ok(Episode {
            index,
            key: r.key.clone(),
            source_path: r.path.clone(),
            task_index: loaded.task_index,
            instruction,
            fps: self.request.fps.unwrap_or(loaded.fps),
            frames,
            cameras,
            actions,
            action_dim,
            state,
            state_dim,
            true_motion,
        })
    }
}

/// The streams `names` joined end to end per row: (values, dim, rows).
fn join(
    vectors: &[Vector],
    names: &[String],
) -> std::result::Result<(Vec<f32>, usize, usize), String> {
    let parts: Vec<&Vector> = names
        .iter()
        .map(|n| {
            vectors
                .iter()
                .find(|v| &v.name == n)
                .ok_or_else(|| format!("the source did not read {n}"))
        })
        .collect::<std::result::Result<_, _>>()?;
    let rows_of = |v: &Vector| {
        if v.dim == 0 || !v.values.len().is_multiple_of(v.dim) {
            Err(format!(
                "{}: {} values are not whole rows of {}",
                v.name,
                v.values.len(),
                v.dim
            ))
        } else {
            Ok(v.values.len() / v.dim)
        }
    };
    let Some(first) = parts.first() else {
        return Err("no stream is named for it".into());
    };
    let rows = rows_of(first)?;
    for part in &parts[1..] {
        let these = rows_of(part)?;
        if these != rows {
            return Err(format!(
                "{} has {rows} rows, {} has {these}",
                parts[0].name, part.name
            ));
        }
    }
    if parts.len() == 1 {
        return Ok((parts[0].values.clone(), parts[0].dim, rows));
    }
    let dim: usize = parts.iter().map(|p| p.dim).sum();
    let mut values = Vec::with_capacity(rows * dim);
    for t in 0..rows {
        for part in &parts {
            values.extend_from_slice(&part.values[t * part.dim..(t + 1) * part.dim]);
        }
    }
    Ok((values, dim, rows))
}
