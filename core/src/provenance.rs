//! Where a label column came from: the stage that made it, the model and weights behind it, their licence
//! and the parameters. Recorded in every shard's metadata and in the data card; `train` reads it back to warn
//! about columns that are not labels.

use serde::{Deserialize, Serialize};

/// The licence recorded for a column made with random test weights: such a column is never a label.
pub const RANDOM_TEST_WEIGHTS: &str = "random test weights, not a label";

/// Provenance of a label column.
///
/// Fields are declared in alphabetical order: the JSON is part of the shard bytes (see
/// [`LabelColumn`](crate::schema::LabelColumn)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub licence: String,
    /// The stage's canonical parameters (also part of its cache key).
    pub params: serde_json::Value,
    /// The algorithm or model (with its weights file) that produced the values.
    pub producer: String,
    pub stage: String,
    pub stage_version: u32,
    /// SHA-256 of the weights file, for model stages.
    pub weights_sha256: Option<String>,
}

impl Provenance {
    /// Whether the column comes from random test weights (and so is not a label).
    pub fn is_random_test_weights(&self) -> bool {
        self.licence == RANDOM_TEST_WEIGHTS
    }
}

/// Where a label model's weights came from.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightsOrigin {
    /// e.g. "Depth-Anything V2 vits", "SAM image encoder vit_b".
    pub model: String,
    /// The weights file's name.
    pub file: String,
    pub sha256: String,
    /// The weights' licence, or [`RANDOM_TEST_WEIGHTS`].
    pub licence: String,
    pub random_test_weights: bool,
}

impl WeightsOrigin {
    /// The producer recorded for the columns the model makes.
    pub fn producer(&self) -> String {
        let mut producer = format!("{} (deltavla Burn port), weights {}", self.model, self.file);
        if self.random_test_weights {
            producer.push_str(" — random test weights, not a label");
        }
        producer
    }
}
