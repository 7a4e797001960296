//! The run's data card: what was read, how it was labelled, what was written. [`CardParts`] is what the
//! options, the sources and the shards' layout fix; [`SummaryTotals`] what the episodes add. A plain run
//! has both at its end; a planned worker records both with each shard and the merge writes the card.

use std::path::Path;

use deltavla_core::ShardManifest;
use deltavla_kernels::Engine;
use serde::{Deserialize, Serialize};

use crate::card::{self, CardInput, Quarantined, StageRecord};
use crate::error::{PipelineError, Result};
use crate::orientation::CANONICAL_ORIENTATION;
use crate::shards::ShardLayout;
use crate::stages::StageSet;

use super::statistics::SummaryTotals;
use super::{stage_set, Input, RunOptions};

/// The card's description of the input, the stages and the columns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CardParts {
    pub dataset: String,
    pub synthetic: bool,
    pub source_description: String,
    pub source_format: String,
    pub source_roles: serde_json::Value,
    pub orientation: String,
    pub engine: String,
    pub stages: Vec<StageRecord>,
    pub columns: serde_json::Value,
}

pub(super) fn card_parts(
    options: &RunOptions,
    input: &Input,
    engine: Engine<'_>,
    stages: &StageSet,
    layout: &ShardLayout,
) -> Result<CardParts> {
    let columns = serde_json::to_value(layout.label_columns())
        .map_err(|e| PipelineError::Other(format!("label column metadata: {e}")))?;
    Ok(CardParts {
        dataset: options.dataset.clone(),
        source_format: input.formats.join(" + "),
        synthetic: input.synthetic,
        source_description: if input.synthetic {
            "embedded synthetic LIBERO-like sample (deltavla), read back through the LeRobot v2 and LIBERO HDF5 readers".into()
        } else {
            match (&options.source_url, &options.source) {
                (Some(url), Some(mirror)) => input
                    .description
                    .replace(&mirror.display().to_string(), url),
                _ => input.description.clone(),
            }
        },
        source_roles: input
            .sources
            .iter()
            .map(|source| {
                let mut roles = serde_json::json!(source.roles().to_map());
                if let Some(text) = &options.roles.instruction {
                    roles["instruction_text"] = text.as_str().into();
                }
                if let Some(fps) = options.roles.fps {
                    roles["fps"] = fps.into();
                }
                roles
            })
            .collect(),
        orientation: if options.roles.rotate_180 {
            format!(
                "{CANONICAL_ORIENTATION}; --rotate-180: every frame was also turned 180° on ingest"
            )
        } else {
            CANONICAL_ORIENTATION.to_string()
        },
        engine: engine.name(),
        stages: stage_set::stage_records(stages, layout),
        columns,
    })
}

/// Writes `out`'s data card.
pub(crate) fn write_card(
    out: &Path,
    parts: &CardParts,
    totals: &SummaryTotals,
    manifest: &ShardManifest,
    quarantined: Vec<Quarantined>,
    plan: Option<serde_json::Value>,
    throughput: serde_json::Value,
) -> Result<()> {
    let card = card::card_json(&CardInput {
        dataset: &parts.dataset,
        source_format: parts.source_format.clone(),
        synthetic: parts.synthetic,
        source_description: parts.source_description.clone(),
        source_roles: parts.source_roles.clone(),
        source_content_sha256: totals.source_content_sha256(),
        plan,
        orientation: parts.orientation.clone(),
        engine: parts.engine.clone(),
        episodes: totals.episodes,
        frames: totals.frames,
        stages: parts.stages.clone(),
        columns: parts.columns.clone(),
        statistics: totals.statistics.to_json(),
        manifest,
        quarantined,
        thumbnails: totals.thumbnails.clone(),
        throughput,
    });
    card::write_card(out, &card)
}
