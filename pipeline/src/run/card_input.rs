//! The run's data card: what was read, how it was labelled, what was written.

use deltavla_core::ShardManifest;
use deltavla_kernels::Engine;

use crate::card::{self, CardInput, Quarantined};
use crate::error::{PipelineError, Result};
use crate::orientation::CANONICAL_ORIENTATION;
use crate::shards::ShardLayout;
use crate::stages::StageSet;

use super::statistics::Summary;
use super::{stage_set, Input, RunOptions};

#[allow(clippy::too_many_arguments)]
pub(super) fn write_run_card(
    options: &RunOptions,
    input: &Input,
    engine: Engine<'_>,
    stages: &StageSet,
    layout: &ShardLayout,
    manifest: &ShardManifest,
    summary: Summary<'_>,
    quarantined: Vec<Quarantined>,
    throughput: serde_json::Value,
) -> Result<()> {
    let columns = serde_json::to_value(layout.label_columns())
        .map_err(|e| PipelineError::Other(format!("label column metadata: {e}")))?;
    let card = card::card_json(&CardInput {
        dataset: &options.dataset,
        source_format: input.formats.join(" + "),
        synthetic: input.synthetic,
        source_description: if input.synthetic {
            "embedded synthetic LIBERO-like sample (deltavla), read back through the LeRobot v2 and LIBERO HDF5 readers".into()
        } else {
            input.description.clone()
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
        source_content_sha256: summary.source_content_sha256(),
        orientation: if options.roles.rotate_180 {
            format!(
                "{CANONICAL_ORIENTATION}; --rotate-180: every frame was also turned 180° on ingest"
            )
        } else {
            CANONICAL_ORIENTATION.to_string()
        },
        engine: engine.name(),
        episodes: summary.episodes,
        frames: summary.frames,
        stages: stage_set::stage_records(stages, layout),
        columns,
        statistics: summary.statistics.to_json(),
        manifest,
        quarantined,
        thumbnails: summary.thumbnails,
        throughput,
    });
    card::write_card(&options.out, &card)
}
