//! The label stages. Motion runs on every input; depth and semantics need model weights and their ports.

pub mod motion;

/// A stage of the plan that did not run, and why; recorded in the data card.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SkippedStage {
    pub name: &'static str,
    pub reason: String,
}

/// The model-label stages that are not available in this build.
pub fn unavailable_stages(weights: Option<&std::path::Path>) -> Vec<SkippedStage> {
    let why = |model: &str| {
        match weights {
        None => format!("no --weights given; {model} labels also need the {model} port, which is not in this build yet"),
        Some(dir) => format!(
            "the {model} port is not in this build yet, so weights in {} were not used",
            dir.display()
        ),
    }
    };
    vec![
        SkippedStage {
            name: "depth",
            reason: why("Depth-Anything V2"),
        },
        SkippedStage {
            name: "semantics",
            reason: why("SAM image encoder"),
        },
    ]
}
