//! The shard schema, as both binaries see it: column names, metadata keys, the element types of label
//! columns and the `deltavla.label_columns` record each shard carries. `prep` writes through these names,
//! `train` reads through them; no column name is spelled anywhere else. docs/shard-schema.md describes the
//! format for people.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::provenance::Provenance;

/// Bumped whenever a column, its type or its meaning changes; `train` refuses other versions.
pub const SCHEMA_VERSION: u32 = 1;
/// Parquet's `created_by`, pinned so shard bytes do not depend on the parquet crate's version.
pub const CREATED_BY: &str = "deltavla prep (shard schema v1)";
/// The shard manifest in an output directory.
pub const MANIFEST_FILE: &str = "shards.json";

/// Canonical camera names (LIBERO's): the main camera is the one labels are computed on.
pub mod camera {
    /// The main camera (LIBERO's agent view); motion, depth and semantics are computed on it.
    pub const MAIN: &str = "agentview";
    /// The wrist camera (LIBERO's eye-in-hand view).
    pub const WRIST: &str = "wrist";
}

/// Column names of a shard, one row per frame.
pub mod column {
    pub const EPISODE_INDEX: &str = "episode_index";
    pub const FRAME_INDEX: &str = "frame_index";
    pub const TIMESTAMP: &str = "timestamp";
    pub const TASK_INDEX: &str = "task_index";
    pub const INSTRUCTION: &str = "instruction";
    pub const EPISODE_KEY: &str = "episode_key";
    pub const STATE: &str = "observation.state";
    pub const ACTION: &str = "action";
    /// Prefix of the camera columns (PNG bytes per frame): `observation.images.<camera>`.
    pub const IMAGE_PREFIX: &str = "observation.images.";
    pub const MOTION_DISPLACEMENT: &str = "motion.displacement";
    pub const MOTION_VISIBLE: &str = "motion.visible";
    pub const MOTION_MASK: &str = "motion.mask";
    pub const MOTION_TARGET_FRAME: &str = "motion.target_frame_index";
    /// The wrist camera's motion columns (`--motion-cameras main,wrist`), as the main camera's.
    pub const MOTION_WRIST_DISPLACEMENT: &str = "motion.wrist.displacement";
    pub const MOTION_WRIST_VISIBLE: &str = "motion.wrist.visible";
    pub const MOTION_WRIST_MASK: &str = "motion.wrist.mask";
    pub const DEPTH: &str = "depth";
    pub const SEMANTICS: &str = "semantics";

    /// The column holding `camera`'s frames.
    pub fn image(camera: &str) -> String {
        format!("{IMAGE_PREFIX}{camera}")
    }
}

/// Keys of the shard file's key-value metadata.
pub mod metadata {
    pub const SCHEMA_VERSION: &str = "deltavla.schema_version";
    pub const ORIENTATION: &str = "deltavla.orientation";
    pub const ENGINE: &str = "deltavla.engine";
    /// JSON: column name → [`LabelColumn`](super::LabelColumn).
    pub const LABEL_COLUMNS: &str = "deltavla.label_columns";
}

/// Element type of a label column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Element {
    F32,
    /// IEEE half precision, stored as its bit pattern (model labels: depth, semantics).
    F16,
    U8,
    U32,
}

impl Element {
    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            Element::F32 | Element::U32 => 4,
            Element::F16 => 2,
            Element::U8 => 1,
        }
    }
}

/// What a shard records about one label column.
///
/// The JSON object's key order is part of the shard bytes: fields are declared in alphabetical order, so the
/// object reads the same whether or not serde_json keeps insertion order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelColumn {
    pub element: Element,
    pub meaning: String,
    pub provenance: Provenance,
    /// Shape of one frame's value (`[]` for a scalar per frame).
    pub shape_per_frame: Vec<usize>,
}

/// Every label column of a shard, by name.
pub type LabelColumns = BTreeMap<String, LabelColumn>;

/// The JSON stored under [`metadata::LABEL_COLUMNS`].
pub fn label_columns_json(columns: &LabelColumns) -> serde_json::Result<String> {
    serde_json::to_string(columns)
}

/// Parses the JSON stored under [`metadata::LABEL_COLUMNS`].
pub fn parse_label_columns(text: &str) -> serde_json::Result<LabelColumns> {
    serde_json::from_str(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_columns_round_trip_and_keep_their_field_order() {
        let mut columns = LabelColumns::new();
        columns.insert(
            column::DEPTH.to_string(),
            LabelColumn {
                element: Element::F16,
                meaning: "m".into(),
                provenance: Provenance {
                    licence: "l".into(),
                    params: serde_json::json!({"b": 1, "a": 2}),
                    producer: "p".into(),
                    stage: "depth".into(),
                    stage_version: 2,
                    weights_sha256: Some("ab".into()),
                },
                shape_per_frame: vec![4, 5],
            },
        );
        let text = label_columns_json(&columns).unwrap();
        // Keys sorted at every level, as a `serde_json::Value` would write them.
        let as_value = serde_json::to_value(&columns).unwrap().to_string();
        assert_eq!(text, as_value);
        assert!(text.starts_with(r#"{"depth":{"element":"f16","meaning":"m","provenance":{"licence":"l","params":{"a":2,"b":1}"#), "{text}");
        assert_eq!(parse_label_columns(&text).unwrap(), columns);
        assert!(parse_label_columns(r#"{"depth": {"element": "f64"}}"#).is_err());
        assert_eq!(column::image(camera::MAIN), "observation.images.agentview");
    }
}
