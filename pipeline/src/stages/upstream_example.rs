//! A test-only stage that shows what adding a stage takes: this file and one line in the registry. It reads
//! the motion stage's output (a declared stage input) and stores, per frame, the fraction of mask cells
//! that move. Its test runs the whole job and checks the column, its provenance, the card, and that a change
//! upstream recomputes it.

use serde_json::json;

use deltavla_core::schema::column::MOTION_MASK;

use crate::dag::{
    ColumnSpec, Element, Producer, Stage, StageContext, StageInput, StageOutput, Upstream,
};
use crate::episode::Episode;
use crate::error::{PipelineError, Result};
use crate::stages::{Planned, StageSetup};

const COVERAGE: &str = "motion_coverage";

struct MotionCoverage;

pub(crate) fn plan(_setup: &StageSetup<'_>) -> Result<Planned> {
    Ok(Planned::Runs(Box::new(MotionCoverage)))
}

impl Stage for MotionCoverage {
    fn name(&self) -> &'static str {
        "motion_coverage"
    }

    fn version(&self) -> u32 {
        1
    }

    fn params(&self) -> serde_json::Value {
        json!({"of": MOTION_MASK})
    }

    fn inputs(&self) -> Vec<StageInput> {
        vec![StageInput::Stage("motion")]
    }

    fn producer(&self) -> Producer {
        Producer {
            name: "mean of the motion mask (test stage)".into(),
            licence: "Apache-2.0".into(),
            weights_sha256: None,
        }
    }

    fn columns_for(&self, _episode: &Episode) -> Vec<ColumnSpec> {
        vec![ColumnSpec {
            name: COVERAGE,
            element: Element::F32,
            shape: vec![],
            meaning: "fraction of the frame's motion-mask cells that move",
        }]
    }

    fn run(
        &self,
        _context: &StageContext<'_>,
        episode: &Episode,
        upstream: &Upstream<'_>,
    ) -> Result<StageOutput> {
        let mask = upstream
            .output("motion")?
            .u8s(MOTION_MASK)
            .ok_or_else(|| PipelineError::Other("the motion stage wrote no mask".into()))?;
        let cells = mask.len() / episode.frames.max(1);
        let coverage: Vec<f32> = mask
            .chunks_exact(cells.max(1))
            .map(|frame| frame.iter().map(|&m| f32::from(m)).sum::<f32>() / cells as f32)
            .collect();
        let mut output = StageOutput::default();
        output.push_f32(COVERAGE, vec![episode.frames], &coverage);
        Ok(output)
    }
}

#[cfg(test)]
mod tests {
    use std::fs::File;

    use arrow_array::{Array, FixedSizeListArray, Float32Array, UInt8Array};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    use super::*;
    use crate::run::run;
    use crate::stages::motion::MotionParams;

    fn options(out: &std::path::Path, motion: MotionParams) -> crate::run::RunOptions {
        // The tracker is LK either way: no weights are given.
        crate::run::sample_options(out, motion)
    }

    #[test]
    fn a_stage_that_reads_another_stage_runs_from_one_file_and_one_registry_line() {
        let out = std::env::temp_dir().join(format!("deltavla-upstream-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let first = run(&options(&out, MotionParams::default())).unwrap();
        let stages = 2; // motion and this one (no weights: depth and semantics are skipped)
        assert_eq!(first.stage_runs_computed, stages * first.episodes);

        // The column is in every shard, equal to the mean of the motion mask of its row.
        let manifest = deltavla_core::ShardManifest::load(&out).unwrap();
        let mut rows = 0;
        for shard in &manifest.shards {
            let reader = ParquetRecordBatchReaderBuilder::try_new(
                File::open(out.join(&shard.file)).unwrap(),
            )
            .unwrap()
            .build()
            .unwrap();
            for batch in reader {
                let batch = batch.unwrap();
                let coverage = batch.column_by_name(COVERAGE).unwrap();
                let coverage = coverage.as_any().downcast_ref::<Float32Array>().unwrap();
                let mask = batch.column_by_name(MOTION_MASK).unwrap();
                let mask = mask.as_any().downcast_ref::<FixedSizeListArray>().unwrap();
                for row in 0..batch.num_rows() {
                    let cells = mask.value(row);
                    let cells = cells.as_any().downcast_ref::<UInt8Array>().unwrap();
                    let moving = cells.values().iter().filter(|&&m| m == 1).count();
                    assert_eq!(coverage.value(row), moving as f32 / cells.len() as f32);
                    rows += 1;
                }
            }
        }
        assert_eq!(rows, first.frames);

        // The card records the stage, what it read, and the column's provenance.
        let card = crate::card::read_card_json(&out);
        let record = crate::card::stage_record(&card, "motion_coverage");
        assert_eq!(record["status"], "ran");
        assert_eq!(record["inputs"], json!(["stage motion"]));
        assert_eq!(record["outputs"], json!([COVERAGE]));
        assert_eq!(
            card["columns"][COVERAGE]["provenance"]["stage"],
            "motion_coverage"
        );

        // Unchanged: nothing recomputed. A motion parameter changed: motion recomputes, and so does this
        // stage, whose own parameters did not change but whose input's key did.
        let again = run(&options(&out, MotionParams::default())).unwrap();
        assert_eq!(again.stage_runs_computed, 0);
        let changed = MotionParams {
            threshold_px: 2.0,
            ..MotionParams::default()
        };
        let after = run(&options(&out, changed)).unwrap();
        assert_eq!(after.stage_runs_computed, stages * after.episodes);
        std::fs::remove_dir_all(&out).unwrap();
    }
}
