//! Depth-Anything V2 against the reference PyTorch run (`../shared/fixtures`, or `$FIXTURES_DIR`): every
//! tensor the manifest lists for the square and the non-square input, with weights from the `.safetensors`
//! and from the `.pth` copy, within the manifest's tolerances, on Flex and on Burn's wgpu device. Also: the parameter tree of the official
//! ViT-S/B/L configs equals the official checkpoints' key lists, and bad checkpoints are reported fully.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use std::collections::BTreeMap;
use std::path::Path;

use burn::prelude::*;
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::assert_close;
use deltavla_kernels::testing::fixtures::{
    as_usize, checkpoint_listing, key_tree_diff, Consumer, Fixture, Manifest,
};
use deltavla_models::{Checkpoint, DepthAnythingConfig, DepthAnythingV2, WeightError};
use deltavla_models::{DinoV2Config, DptHeadConfig};
use serde_json::Value;

/// A parity run reads one of the two weight files and every tensor of the fixture.
const PARITY_SAFETENSORS: Consumer = Consumer {
    fixture: "depth_anything_v2_tiny",
    files: &["weights", "io"],
    tensors: &["*"],
};
const PARITY_PTH: Consumer = Consumer {
    fixture: "depth_anything_v2_tiny",
    files: &["weights_pth", "io"],
    tensors: &["*"],
};
const BOTH_WEIGHT_FILES: Consumer = Consumer {
    fixture: "depth_anything_v2_tiny",
    files: &["weights", "weights_pth"],
    tensors: &[],
};
const WEIGHTS: Consumer = Consumer {
    fixture: "depth_anything_v2_tiny",
    files: &["weights"],
    tensors: &[],
};
/// The reduced model's config alone.
const CONFIG: Consumer = Consumer {
    fixture: "depth_anything_v2_tiny",
    files: &[],
    tensors: &[],
};
/// The preprocessing fixture's model run: its tensors through the weights it names.
const AT_MODEL_RESOLUTION: Consumer = Consumer {
    fixture: "depth_anything_v2_preprocess",
    files: &["weights", "io"],
    tensors: &["*_tensor", "*_depth_model_res"],
};

/// The device of the tests that only load or inspect weights.
fn device() -> Device {
    Device::flex()
}

fn usizes(value: &Value, what: &str) -> Vec<usize> {
    value
        .as_array()
        .unwrap_or_else(|| panic!("{what}: expected an array"))
        .iter()
        .map(|v| as_usize(v, what))
        .collect()
}

/// The reduced config, read from the manifest's constructor arguments.
fn tiny_config(fixture: &Fixture) -> DepthAnythingConfig {
    let vit = fixture.config_section("pretrained");
    let head = fixture.config_section("depth_head");
    let get = |v: &Value, k: &str| as_usize(&v[k], k);
    assert_eq!(vit["num_register_tokens"], 0, "registers are not supported");
    assert_eq!(head["use_bn"], false);
    assert_eq!(head["use_clstoken"], false);
    let out = usizes(&head["out_channels"], "out_channels");
    let taps = usizes(
        &fixture.config()["intermediate_layer_idx"],
        "intermediate_layer_idx",
    );
    DepthAnythingConfig {
        encoder_name: "tiny".into(),
        encoder: DinoV2Config {
            patch: get(vit, "patch_size"),
            dim: get(vit, "embed_dim"),
            depth: get(vit, "depth"),
            heads: get(vit, "num_heads"),
            mlp_ratio: vit["mlp_ratio"].as_f64().expect("mlp_ratio"),
            native_grid: get(vit, "img_size") / get(vit, "patch_size"),
            layer_norm_eps: 1e-6,
            interpolate_offset: vit["interpolate_offset"]
                .as_f64()
                .expect("interpolate_offset"),
        },
        head: DptHeadConfig {
            in_channels: get(head, "in_channels"),
            features: get(head, "features"),
            out_channels: [out[0], out[1], out[2], out[3]],
        },
        taps: [taps[0], taps[1], taps[2], taps[3]],
    }
}

fn values<const D: usize>(t: &Tensor<D>) -> (Vec<usize>, Vec<f32>) {
    let data = t.to_data();
    (
        data.shape().to_vec(),
        data.try_to_vec::<f32>().expect("f32 tensor"),
    )
}

/// Runs every input the manifest lists (`<case>_x`) and compares every tensor it lists for that case.
fn check_against_reference(weights_role: &str, device: &Device) {
    let manifest = Manifest::load();
    let fixture = manifest.fixture(if weights_role == "weights" {
        &PARITY_SAFETENSORS
    } else {
        &PARITY_PTH
    });
    let cfg = tiny_config(&fixture);
    let checkpoint = Checkpoint::open(&fixture.file(weights_role)).expect("open fixture weights");
    let model =
        DepthAnythingV2::from_checkpoint(&checkpoint, &cfg, device).expect("load fixture weights");
    let io = fixture.tensors("io");
    let names = fixture.tensor_names().to_vec();
    let is_input = |name: &str| fixture.tensor_meta(name)["role"] == "input";
    let cases: Vec<String> = (names.iter())
        .filter(|n| is_input(n))
        .map(|n| {
            n.strip_suffix("_x")
                .unwrap_or_else(|| panic!("{n}: inputs are named <case>_x"))
                .to_string()
        })
        .collect();
    assert!(!cases.is_empty(), "the manifest lists no input");
    let mut compared = 0;
    for case in &cases {
        let input = io.f32(&format!("{case}_x"));
        let shape: [usize; 4] = input.shape.clone().try_into().expect("4-d input");
        let x = Tensor::<4>::from_data(TensorData::new(input.data, shape), device);
        let trace = model.trace(x);
        let mut ours: BTreeMap<String, (Vec<usize>, Vec<f32>)> = BTreeMap::new();
        ours.insert("pos_embed".into(), values(&trace.pos_embed));
        for (i, layer) in trace.layers.iter().enumerate() {
            ours.insert(format!("layer{i}_patch"), values(&layer.patches));
            ours.insert(format!("layer{i}_cls"), values(&layer.class));
        }
        ours.insert("head_refinenet4".into(), values(&trace.head.refinenet4));
        ours.insert("head_output_conv1".into(), values(&trace.head.output_conv1));
        ours.insert("head_pre_relu".into(), values(&trace.head.pre_relu));
        ours.insert("depth".into(), values(&trace.depth));
        let prefix = format!("{case}_");
        for name in names.iter().filter(|n| n.starts_with(&prefix)) {
            if is_input(name) {
                continue;
            }
            let short = &name[prefix.len()..];
            let (shape, data) = ours
                .get(short)
                .unwrap_or_else(|| panic!("{name}: the port does not produce this tensor"));
            let expected = io.f32(name);
            assert_eq!(shape, &expected.shape, "{name}: shape");
            assert_eq!(shape, &fixture.shape(name), "{name}: manifest shape");
            assert_close(
                &format!("{weights_role}: {name} on {device:?}"),
                data,
                &expected.data,
                fixture.tolerance(name),
            );
            compared += 1;
        }
    }
    let outputs = names.iter().filter(|n| !is_input(n)).count();
    assert_eq!(
        compared, outputs,
        "every output the manifest lists is compared"
    );
}

burn_device_tests! {
    fn depth_anything_parity_safetensors_weights(device) {
        check_against_reference("weights", &device);
    }

    fn depth_anything_parity_pth_weights(device) {
        check_against_reference("weights_pth", &device);
    }
}

/// `DepthAnythingV2.forward` on each preprocessed picture of `depth_anything_v2_preprocess` (non-native,
/// non-square sizes), with the weights that fixture names.
fn check_at_model_resolution(device: &Device) {
    let manifest = Manifest::load();
    let cfg = tiny_config(&manifest.fixture(&CONFIG));
    let fixture = manifest.fixture(&AT_MODEL_RESOLUTION);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open weights");
    let model = DepthAnythingV2::from_checkpoint(&checkpoint, &cfg, device).expect("load");
    let io = fixture.tensors("io");
    let cases: Vec<String> = (fixture.tensor_names().iter())
        .filter_map(|n| n.strip_suffix("_depth_model_res"))
        .map(str::to_string)
        .collect();
    assert!(!cases.is_empty(), "the fixture lists no model run");
    for case in cases {
        let input = io.f32(&format!("{case}_tensor"));
        let shape: [usize; 4] = input.shape.clone().try_into().expect("4-d input");
        let depth = model.forward(Tensor::<4>::from_data(
            TensorData::new(input.data, shape),
            device,
        ));
        let name = format!("{case}_depth_model_res");
        let expected = io.f32(&name);
        let (dims, data) = values(&depth);
        assert_eq!(dims, expected.shape, "{name}: shape");
        assert_close(
            &format!("{name} on {device:?}"),
            &data,
            &expected.data,
            fixture.tolerance(&name),
        );
    }
}

burn_device_tests! {
    fn depth_anything_parity_at_model_resolution(device) {
        check_at_model_resolution(&device);
    }
}

#[test]
fn depth_anything_parity_both_weight_files_hold_the_same_tensors() {
    let fixture = Manifest::load().fixture(&BOTH_WEIGHT_FILES);
    let open = |role: &str| Checkpoint::open(&fixture.file(role)).expect("open");
    let (st, pth) = (open("weights"), open("weights_pth"));
    assert_eq!(
        st.tensors.len(),
        fixture.json["weights"]["num_tensors"].as_u64().unwrap() as usize
    );
    assert_eq!(
        st.tensors.keys().collect::<Vec<_>>(),
        pth.tensors.keys().collect::<Vec<_>>()
    );
    for (key, t) in &st.tensors {
        assert_eq!(t.shape, pth.tensors[key].shape, "{key}");
        assert_eq!(t.values, pth.tensors[key].values, "{key}");
    }
}

type KeyTree = BTreeMap<String, Vec<usize>>;

fn official_keys(model: &str) -> KeyTree {
    checkpoint_listing(model).keys
}

#[test]
fn depth_anything_key_tree_matches_official_vits_vitb_vitl() {
    for (name, cfg) in [
        ("depth_anything_v2_vits", DepthAnythingConfig::vits()),
        ("depth_anything_v2_vitb", DepthAnythingConfig::vitb()),
        ("depth_anything_v2_vitl", DepthAnythingConfig::vitl()),
    ] {
        let ours: KeyTree = DepthAnythingV2::expected_keys(&cfg, &device())
            .into_iter()
            .collect();
        let theirs = official_keys(name);
        let d = key_tree_diff(&ours, &theirs);
        assert!(
            d.is_empty(),
            "{name}: the port's parameter tree differs:\n{d}"
        );
        let params: usize = ours.values().map(|s| s.iter().product::<usize>()).sum();
        let manifest = Manifest::load();
        let expected = manifest_param_count(&manifest, name);
        assert_eq!(params, expected, "{name}: parameter count");
    }
}

/// The parameter count the manifest states for an official checkpoint.
fn manifest_param_count(manifest: &Manifest, name: &str) -> usize {
    let entry = (manifest.checkpoint_keys(name))
        .unwrap_or_else(|| panic!("the manifest lists no checkpoint_keys.{name}"));
    as_usize(&entry["num_parameters"], name)
}

#[test]
fn depth_anything_key_tree_of_the_tiny_config_matches_the_fixture_file() {
    let fixture = Manifest::load().fixture(&WEIGHTS);
    let cfg = tiny_config(&fixture);
    let ours: KeyTree = DepthAnythingV2::expected_keys(&cfg, &device())
        .into_iter()
        .collect();
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open");
    let theirs: KeyTree = checkpoint
        .tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.shape.clone()))
        .collect();
    let d = key_tree_diff(&ours, &theirs);
    assert!(d.is_empty(), "tiny config vs fixture weights:\n{d}");
}

fn write_safetensors(path: &Path, tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>) {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, (s, v))| {
            (
                k.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                s.clone(),
            )
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(k, b, s)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .expect("view"),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, path).expect("write safetensors");
}

#[test]
fn depth_anything_bad_checkpoints_are_reported_with_every_problem() {
    let fixture = Manifest::load().fixture(&WEIGHTS);
    let cfg = tiny_config(&fixture);
    let good = Checkpoint::open(&fixture.file("weights")).expect("open");
    let mut tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)> = good
        .tensors
        .iter()
        .map(|(k, t)| (k.clone(), (t.shape.clone(), t.values.clone())))
        .collect();
    tensors.remove("depth_head.scratch.output_conv1.bias");
    // Any block's qkv projection will do (the fixture's depth decides how many there are).
    let qkv_key = (tensors.keys())
        .find(|k| k.starts_with("pretrained.blocks.") && k.ends_with(".attn.qkv.weight"))
        .expect("a qkv weight")
        .clone();
    let qkv = tensors.remove(&qkv_key).expect("qkv");
    let misshaped = format!(
        "mis-shaped: {qkv_key}: model expects {:?}, file has {:?}",
        qkv.0,
        [qkv.0[0] / 3, qkv.0[1] * 3]
    );
    tensors.insert(qkv_key, (vec![qkv.0[0] / 3, qkv.0[1] * 3], qkv.1));
    tensors.insert(
        "depth_head.resize_layers.2.weight".into(),
        (vec![1], vec![0.0]),
    );
    let dir = std::env::temp_dir().join(format!("deltavla-bad-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let path = dir.join("bad.safetensors");
    write_safetensors(&path, &tensors);
    let bad = Checkpoint::open(&path).expect("readable");
    let err = DepthAnythingV2::from_checkpoint(&bad, &cfg, &device()).expect_err("must not load");
    let text = err.to_string();
    assert!(matches!(err, WeightError::Mismatch { .. }), "{text}");
    for needle in [
        "bad.safetensors",
        "1 missing, 1 mis-shaped, 1 unexpected",
        "missing:    depth_head.scratch.output_conv1.bias",
        misshaped.as_str(),
        "unexpected: depth_head.resize_layers.2.weight [1]",
    ] {
        assert!(text.contains(needle), "error lacks '{needle}':\n{text}");
    }
    // Not a checkpoint at all: a clear read error naming the file, for both formats.
    let junk_pth = dir.join("junk.pth");
    std::fs::write(&junk_pth, b"definitely not a zip or a pickle").expect("write");
    let err = Checkpoint::open(&junk_pth).expect_err("junk .pth");
    assert!(err.to_string().contains("junk.pth"), "{err}");
    let junk_st = dir.join("junk.safetensors");
    std::fs::write(&junk_st, b"\x05\x00\x00\x00\x00\x00\x00\x00{bad}").expect("write");
    let err = Checkpoint::open(&junk_st).expect_err("junk safetensors");
    assert!(err.to_string().contains("junk.safetensors"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
