//! What the OpenVLA tests share: the fixture declarations, the reduced config read from the manifest, the
//! fixture's inputs, and Hugging Face directories written by the `safetensors` library.

use std::path::{Path, PathBuf};
use std::process::Command;

use burn::prelude::*;
use deltavla_kernels::testing::fixtures::{as_usize, Consumer, Fixture};
use std::collections::BTreeMap;

use deltavla_models::{LlamaConfig, OpenVlaConfig, OpenVlaTrace, TimmVitConfig};

pub const PARITY: Consumer = Consumer {
    fixture: "openvla_tiny",
    files: &["weights", "io"],
    tensors: &["*"],
};
pub const WEIGHTS: Consumer = Consumer {
    fixture: "openvla_tiny",
    files: &["weights"],
    tensors: &[],
};
/// The weights and the model inputs (for runs that compare our model with itself).
pub const INPUTS: Consumer = Consumer {
    fixture: "openvla_tiny",
    files: &["weights", "io"],
    tensors: &["pixel_values", "input_ids"],
};

/// The reduced config, read from the manifest: each featurizer is its timm id's family at the overridden
/// sizes and image size; the LM is the `text_config` as `transformers` reads it.
pub fn tiny_config(fixture: &Fixture) -> OpenVlaConfig {
    let cfg = fixture.config();
    let vit = |section: &str| {
        let s = &cfg[section];
        let id = s["timm_id"].as_str().expect("timm_id");
        let o = &s["overrides"];
        let get = |k: &str| as_usize(&o[k], k);
        TimmVitConfig::for_timm_id(id, as_usize(&s["img_size"], "img_size"))
            .unwrap_or_else(|| panic!("unknown timm id {id}"))
            .with_size(get("embed_dim"), get("depth"), get("num_heads"))
    };
    OpenVlaConfig {
        featurizer: vit("featurizer"),
        fused_featurizer: vit("fused_featurizer"),
        llm: LlamaConfig::from_hf(&cfg["text_config"]).expect("text_config"),
    }
}

pub fn traced(trace: &OpenVlaTrace) -> BTreeMap<&'static str, (Vec<usize>, Vec<f32>)> {
    BTreeMap::from([
        ("dino_patches", values(&trace.dino_patches)),
        ("siglip_patches", values(&trace.siglip_patches)),
        ("projector_out", values(&trace.projector_out)),
        ("llm_inputs_embeds", values(&trace.llm_inputs_embeds)),
        ("llm_last_hidden", values(&trace.llm_last_hidden)),
        ("logits", values(&trace.logits)),
    ])
}

/// Every traced tensor the manifest lists (all but its inputs) against the fixture's reference values, by
/// `check(name, ours, reference)`, after checking shapes against the reference and the manifest; the
/// trace may hold nothing the manifest does not list.
pub fn compare_traced(
    fixture: &Fixture,
    trace: &OpenVlaTrace,
    mut check: impl FnMut(&str, &[f32], &[f32]),
) {
    let ours = traced(trace);
    let io = fixture.tensors("io");
    let mut compared = 0;
    for name in fixture.tensor_names() {
        if fixture.tensor_meta(name)["role"] == "input" {
            continue;
        }
        let (shape, data) = ours
            .get(name.as_str())
            .unwrap_or_else(|| panic!("{name}: the port does not produce this tensor"));
        let expected = io.f32(name);
        assert_eq!(shape, &expected.shape, "{name}: shape");
        assert_eq!(shape, &fixture.shape(name), "{name}: manifest shape");
        check(name, data, &expected.data);
        compared += 1;
    }
    assert_eq!(
        compared,
        ours.len(),
        "every traced tensor is in the manifest"
    );
}

pub fn values<const D: usize>(t: &Tensor<D>) -> (Vec<usize>, Vec<f32>) {
    let data = t.to_data();
    (
        data.shape().to_vec(),
        data.try_to_vec::<f32>().expect("f32"),
    )
}

pub fn inputs(fixture: &Fixture, device: &Device) -> (Tensor<4>, Vec<Vec<i64>>) {
    let io = fixture.tensors("io");
    let pixels = io.f32("pixel_values");
    let shape: [usize; 4] = pixels.shape.clone().try_into().expect("4-d pixel_values");
    let ids = io.i64("input_ids");
    let s = ids.shape[1];
    let rows = ids.data.chunks(s).map(<[i64]>::to_vec).collect();
    (
        Tensor::from_data(TensorData::new(pixels.data, shape), device),
        rows,
    )
}

/// Python 3 with `modules`, or `None` outside CI (in CI a missing module is a failure: .ci/run installs them).
pub fn python_with(modules: &[&str]) -> Option<&'static str> {
    let probe = format!("import {}", modules.join(", "));
    let ok = Command::new("python3")
        .args(["-c", &probe])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some("python3");
    }
    assert!(
        std::env::var("CI").map_or(true, |v| v != "true"),
        "CI must have python3 with {modules:?} (.ci/run installs them)"
    );
    eprintln!("skipping: python3 with {modules:?} is not installed");
    None
}

pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("deltavla-openvla-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// The fixture weights as a Hugging Face sharded directory, written by the safetensors library.
pub fn sharded(src: &Path, out: &Path, dtype: &str, shards: usize) -> bool {
    let Some(python) = python_with(&["safetensors", "ml_dtypes", "numpy"]) else {
        return false;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/hf_shard.py");
    let status = Command::new(python)
        .arg(script)
        .arg(src)
        .arg(out)
        .args(["--shards", &shards.to_string(), "--dtype", dtype])
        .status()
        .expect("run hf_shard.py");
    assert!(status.success(), "hf_shard.py failed");
    true
}
