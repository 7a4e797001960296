//! The label stages. Motion runs on every input; depth needs Depth-Anything V2 weights and semantics SAM or
//! MobileSAM weights (`--weights DIR`).

pub mod depth;
pub mod model_label;
pub mod motion;
pub mod semantics;

/// A stage of the plan that did not run, and why; recorded in the data card.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SkippedStage {
    pub name: &'static str,
    pub reason: String,
}

/// The model-label stages that will not run, and why.
pub fn unavailable_stages(
    weights: Option<&std::path::Path>,
    depth_ran: bool,
    semantics_ran: bool,
) -> Vec<SkippedStage> {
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
    if !semantics_ran {
        skipped.push(SkippedStage {
            name: "semantics",
            reason: match weights {
                None => "no --weights given (SAM needs sam_vit_b_01ec64.pth, sam_vit_l_0b3195.pth, sam_vit_h_4b8939.pth or mobile_sam.pt)".to_string(),
                Some(dir) => format!(
                    "no SAM weights in {} (looked for sam_vit_b_01ec64/sam_vit_l_0b3195/sam_vit_h_4b8939.pth, mobile_sam.pt, their .safetensors, or {})",
                    dir.display(),
                    semantics::SAM_CONFIG_FILE
                ),
            },
        });
    }
    skipped
}
