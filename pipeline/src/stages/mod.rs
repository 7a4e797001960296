//! The label stages and their registry. Motion runs on every input; depth needs Depth-Anything V2 weights
//! and semantics SAM or MobileSAM weights (`--weights DIR`).
//!
//! Adding a stage takes one file here (the [`Stage`] and a `plan` function that builds it from the run's
//! [`StageSetup`], or says why it cannot run) and one line in [`REGISTRY`].

use std::path::Path;

use crate::dag::Stage;
use crate::error::{PipelineError, Result};

pub mod cotracker;
pub mod depth;
pub mod model_label;
pub mod motion;
pub mod semantics;
#[cfg(test)]
mod upstream_example;

/// What the registry's stages are built from: the run's options and the label models' device.
pub struct StageSetup<'a> {
    /// `--weights DIR`, where the label models' checkpoints are looked for.
    pub weights: Option<&'a Path>,
    pub motion: &'a motion::MotionParams,
    pub tracker: motion::TrackerChoice,
    pub semantics: semantics::SemanticsParams,
    /// Frames per forward pass of the depth model.
    pub depth_batch: usize,
    /// The Burn device the label models run on, and its name as recorded in their parameters.
    pub model_device: &'a burn::tensor::Device,
    pub model_device_name: &'a str,
}

/// A registry entry's answer: the stage, or why it does not run (recorded in the data card).
pub enum Planned {
    Runs(Box<dyn Stage>),
    Skipped(String),
}

/// Builds one stage of the registry from the run's setup.
type PlanStage = fn(&StageSetup<'_>) -> Result<Planned>;

/// Every stage, in the order they run and their columns appear in the shards. A stage may read only
/// stages above it.
const REGISTRY: &[(&str, PlanStage)] = &[
    ("motion", motion::plan),
    ("depth", depth::plan),
    ("semantics", semantics::plan),
    #[cfg(test)]
    ("motion_coverage", upstream_example::plan),
];

/// A stage of the registry that does not run, and why; recorded in the data card.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SkippedStage {
    pub name: &'static str,
    pub reason: String,
}

/// The stages of one run, in registry order, and the ones that do not run.
pub struct StageSet {
    pub stages: Vec<Box<dyn Stage>>,
    pub skipped: Vec<SkippedStage>,
}

impl StageSet {
    /// Builds every registry entry; fails if a stage reads a stage that does not run before it.
    pub fn plan(setup: &StageSetup<'_>) -> Result<StageSet> {
        let mut set = StageSet {
            stages: Vec::new(),
            skipped: Vec::new(),
        };
        for (name, plan) in REGISTRY {
            match plan(setup)? {
                Planned::Runs(stage) => {
                    if stage.name() != *name {
                        return Err(PipelineError::Other(format!(
                            "the registry entry {name} built a stage named {}",
                            stage.name()
                        )));
                    }
                    for upstream in stage.upstream_stages() {
                        if !set.stages.iter().any(|s| s.name() == upstream) {
                            return Err(PipelineError::Other(format!(
                                "stage {} reads stage {upstream}, which does not run before it{}",
                                stage.name(),
                                set.skipped
                                    .iter()
                                    .find(|s| s.name == upstream)
                                    .map(|s| format!(" ({})", s.reason))
                                    .unwrap_or_default()
                            )));
                        }
                    }
                    set.stages.push(stage);
                }
                Planned::Skipped(reason) => set.skipped.push(SkippedStage { name, reason }),
            }
        }
        Ok(set)
    }

    /// Where each stage's stage inputs sit in `stages` (registry order guarantees they come first).
    pub fn upstream_indices(&self) -> Vec<Vec<usize>> {
        self.stages
            .iter()
            .map(|stage| {
                stage
                    .upstream_stages()
                    .iter()
                    .filter_map(|name| self.stages.iter().position(|s| s.name() == *name))
                    .collect()
            })
            .collect()
    }
}
