//! Which of a source's streams play which part of an episode. Every format names its streams its own way
//! (LeRobot features, HDF5 datasets, RLDS feature keys, MCAP topics); the driver picks one per role from
//! what the source offers — the user's `--role ROLE=NAME` first, then the format's defaults — once, when
//! the source is opened, so a missing or misspelt name fails before any episode is read.

use std::collections::BTreeMap;
use std::fmt;

use serde::Serialize;

/// A part of an episode that some stream of the source supplies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    MainCamera,
    WristCamera,
    State,
    Action,
    Instruction,
    /// MCAP only: a topic whose every message starts a new episode.
    EpisodeMarker,
}

/// Every role, in the order the card and errors list them.
pub const ROLES: [Role; 6] = [
    Role::MainCamera,
    Role::WristCamera,
    Role::State,
    Role::Action,
    Role::Instruction,
    Role::EpisodeMarker,
];

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::MainCamera => "main_camera",
            Role::WristCamera => "wrist_camera",
            Role::State => "state",
            Role::Action => "action",
            Role::Instruction => "instruction",
            Role::EpisodeMarker => "episode_marker",
        }
    }

    pub fn parse(name: &str) -> Option<Role> {
        ROLES.into_iter().find(|r| r.name() == name)
    }

    /// What kind of stream can play the role.
    pub fn kind(self) -> Kind {
        match self {
            Role::MainCamera | Role::WristCamera => Kind::Camera,
            Role::State | Role::Action => Kind::Vector,
            Role::Instruction => Kind::Text,
            Role::EpisodeMarker => Kind::Marker,
        }
    }

    /// Vectors may be several streams joined end to end (`ee_states+gripper_states`).
    fn joins(self) -> bool {
        self.kind() == Kind::Vector
    }

    fn required(self) -> bool {
        matches!(self, Role::MainCamera | Role::State | Role::Action)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Camera,
    /// A fixed-length vector per frame.
    Vector,
    Text,
    /// Any stream whose messages mark times.
    Marker,
}

/// The streams a source holds, by kind.
#[derive(Debug, Clone, Default)]
pub struct Offered {
    pub cameras: Vec<String>,
    pub vectors: Vec<String>,
    pub texts: Vec<String>,
    pub markers: Vec<String>,
}

impl Offered {
    fn of(&self, kind: Kind) -> &[String] {
        match kind {
            Kind::Camera => &self.cameras,
            Kind::Vector => &self.vectors,
            Kind::Text => &self.texts,
            Kind::Marker => &self.markers,
        }
    }
}

/// A format's default stream names per role, tried in order (a name may join vectors with `+`).
pub type Defaults = Vec<(Role, Vec<String>)>;

/// The streams chosen for an episode's parts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Roles {
    pub main_camera: String,
    pub wrist_camera: Option<String>,
    /// Streams joined end to end, in order.
    pub state: Vec<String>,
    pub action: Vec<String>,
    /// `None` when `--instruction` gives the text.
    pub instruction: Option<String>,
    pub episode_marker: Option<String>,
}

impl Roles {
    /// role → stream name (joined names with `+`), for the card.
    pub fn to_map(&self) -> BTreeMap<&'static str, String> {
        let mut map = BTreeMap::new();
        map.insert(Role::MainCamera.name(), self.main_camera.clone());
        if let Some(w) = &self.wrist_camera {
            map.insert(Role::WristCamera.name(), w.clone());
        }
        map.insert(Role::State.name(), self.state.join("+"));
        map.insert(Role::Action.name(), self.action.join("+"));
        if let Some(i) = &self.instruction {
            map.insert(Role::Instruction.name(), i.clone());
        }
        if let Some(m) = &self.episode_marker {
            map.insert(Role::EpisodeMarker.name(), m.clone());
        }
        map
    }
}

/// What the user asked for on the command line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RoleChoices {
    /// `--role ROLE=NAME`, in the order given; a later one for the same role wins.
    pub names: Vec<(Role, String)>,
    /// `--instruction TEXT`: every episode's instruction (no instruction stream is read).
    pub instruction: Option<String>,
    /// `--fps`: the frame rate, for sources that record none or are resampled (MCAP).
    pub fps: Option<f32>,
    /// `--rotate-180`: the cameras were mounted upside-down; every frame is turned on ingest.
    pub rotate_180: bool,
}

/// Parses `ROLE=NAME` (`--role`'s value).
pub fn parse_choice(value: &str) -> Result<(Role, String), String> {
    let (role, name) = value
        .split_once('=')
        .ok_or_else(|| format!("'{value}' is not ROLE=NAME"))?;
    let role = Role::parse(role.trim()).ok_or_else(|| {
        format!(
            "unknown role '{role}' (roles: {})",
            ROLES.map(Role::name).join(", ")
        )
    })?;
    let name = name.trim();
    if name.is_empty() {
        return Err(format!("--role {role}= needs a stream name"));
    }
    Ok((role, name.to_string()))
}

/// Picks the stream for every role: the user's choice (which must be offered), else the first default
/// whose streams are all offered. Errors say what the source offers.
pub fn resolve(
    offered: &Offered,
    defaults: &Defaults,
    choices: &RoleChoices,
) -> Result<Roles, String> {
    let pick = |role: Role| -> Result<Option<Vec<String>>, String> {
        let available = offered.of(role.kind());
        let split = |name: &str| -> Vec<String> {
            if role.joins() {
                name.split('+').map(|p| p.trim().to_string()).collect()
            } else {
                vec![name.to_string()]
            }
        };
        let all_there = |parts: &[String]| parts.iter().all(|p| available.contains(p));
        if let Some((_, name)) = choices.names.iter().rev().find(|(r, _)| *r == role) {
            let parts = split(name);
            if !all_there(&parts) {
                return Err(format!(
                    "--role {role}={name}: the source has no such {} stream (it has: {})",
                    kind_name(role.kind()),
                    list(available)
                ));
            }
            return Ok(Some(parts));
        }
        let candidates = defaults
            .iter()
            .find(|(r, _)| *r == role)
            .map(|(_, c)| c.as_slice())
            .unwrap_or_default();
        let found = candidates.iter().map(|c| split(c)).find(|p| all_there(p));
        if found.is_none() && role.required() {
            return Err(format!(
                "no {role} stream: expected one of [{}]; name one with --role {role}=NAME (the source's {} streams: {})",
                candidates.join(", "),
                kind_name(role.kind()),
                list(available)
            ));
        }
        Ok(found)
    };
    let one = |parts: Option<Vec<String>>| parts.and_then(|p| p.into_iter().next());
    let required = |role: Role| -> Result<Vec<String>, String> {
        pick(role)?.ok_or_else(|| format!("no {role} stream"))
    };
    // The parts every episode needs first, then the instruction, which --instruction may give instead.
    let main_camera = required(Role::MainCamera)?
        .into_iter()
        .next()
        .unwrap_or_default();
    let (state, action) = (required(Role::State)?, required(Role::Action)?);
    let instruction = if choices.instruction.is_some() {
        None
    } else {
        let found = one(pick(Role::Instruction)?);
        if found.is_none() {
            return Err(format!(
                "no instruction stream: give every episode's instruction with --instruction TEXT or name a stream with --role instruction=NAME (the source's text streams: {})",
                list(&offered.texts)
            ));
        }
        found
    };
    let roles = Roles {
        main_camera,
        wrist_camera: one(pick(Role::WristCamera)?),
        state,
        action,
        instruction,
        episode_marker: one(pick(Role::EpisodeMarker)?),
    };
    if roles.wrist_camera.as_ref() == Some(&roles.main_camera) {
        return Err(format!(
            "{} plays both main_camera and wrist_camera",
            roles.main_camera
        ));
    }
    Ok(roles)
}

fn kind_name(kind: Kind) -> &'static str {
    match kind {
        Kind::Camera => "camera",
        Kind::Vector => "vector",
        Kind::Text => "text",
        Kind::Marker => "marker",
    }
}

fn list(names: &[String]) -> String {
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn offered() -> Offered {
        let s = |v: &[&str]| v.iter().map(|n| n.to_string()).collect();
        Offered {
            cameras: s(&["front", "hand"]),
            vectors: s(&["pose", "gripper", "cmd"]),
            texts: s(&["task"]),
            markers: vec![],
        }
    }

    fn defaults() -> Defaults {
        let s = |v: &[&str]| v.iter().map(|n| n.to_string()).collect();
        vec![
            (Role::MainCamera, s(&["missing", "front"])),
            (Role::WristCamera, s(&["hand"])),
            (Role::State, s(&["pose+gripper"])),
            (Role::Action, s(&["cmd"])),
            (Role::Instruction, s(&["task"])),
        ]
    }

    #[test]
    fn defaults_are_tried_in_order_and_choices_override_them() {
        let roles = resolve(&offered(), &defaults(), &RoleChoices::default()).unwrap();
        assert_eq!(roles.main_camera, "front");
        assert_eq!(roles.state, vec!["pose", "gripper"]);
        assert_eq!(roles.instruction.as_deref(), Some("task"));
        let choices = RoleChoices {
            names: vec![
                parse_choice("main_camera=hand").unwrap(),
                parse_choice("wrist_camera=front").unwrap(),
                parse_choice("state=gripper").unwrap(),
            ],
            instruction: Some("stack the cups".into()),
            ..Default::default()
        };
        let roles = resolve(&offered(), &defaults(), &choices).unwrap();
        assert_eq!(
            (roles.main_camera.as_str(), roles.wrist_camera.as_deref()),
            ("hand", Some("front"))
        );
        assert_eq!(roles.state, vec!["gripper"]);
        assert_eq!(roles.instruction, None);
    }

    #[test]
    fn unknown_names_and_missing_roles_are_errors_that_list_the_streams() {
        let choices = RoleChoices {
            names: vec![parse_choice("state=pose+velocity").unwrap()],
            ..Default::default()
        };
        let e = resolve(&offered(), &defaults(), &choices).unwrap_err();
        assert!(
            e.contains("pose+velocity") && e.contains("pose, gripper, cmd"),
            "{e}"
        );
        let mut sparse = defaults();
        sparse.retain(|(r, _)| *r != Role::Action);
        let e = resolve(&offered(), &sparse, &RoleChoices::default()).unwrap_err();
        assert!(
            e.contains("no action stream") && e.contains("--role action="),
            "{e}"
        );
        assert!(parse_choice("camera=front")
            .unwrap_err()
            .contains("main_camera"));
        assert!(parse_choice("state").is_err());
    }
}
