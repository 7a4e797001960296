//! The label stages. Motion runs on every input; depth needs Depth-Anything V2 weights (`--weights DIR`);
//! semantics needs the SAM port, which is not in this build yet.

pub mod depth;
pub mod motion;

/// A stage of the plan that did not run, and why; recorded in the data card.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SkippedStage {
    pub name: &'static str,
    pub reason: String,
}

/// The model-label stages that will not run, and why.
pub fn unavailable_stages(weights: Option<&std::path::Path>, depth_ran: bool) -> Vec<SkippedStage> {
    let why = |model: &str| {
        match weights {
        None => format!("no --weights given; {model} labels also need the {model} port, which is not in this build yet"),
        Some(dir) => format!(
            "the {model} port is not in this build yet, so weights in {} were not used",
            dir.display()
        ),
    }
    };
    let mut skipped = Vec::new();
    if !depth_ran {
        skipped.push(SkippedStage {
            name: "depth",
            reason: match weights {
                None => "no --weights given (Depth-Anything V2 needs depth_anything_v2_vits.pth, _vitb or _vitl)".to_string(),
                Some(dir) => format!(
                    "no Depth-Anything V2 weights in {} (looked for depth_anything_v2_vits/vitb/vitl.pth or .safetensors, or {})",
                    dir.display(),
                    depth::CUSTOM_CONFIG_FILE
                ),
            },
        });
    }
    skipped.push(SkippedStage {
        name: "semantics",
        reason: why("SAM image encoder"),
    });
    skipped
}
