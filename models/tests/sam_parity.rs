//! SAM's image encoder against the reference PyTorch run (`sam_vit_tiny` in `../shared/fixtures`, or
//! `$FIXTURES_DIR`): the windowed block, the global block and the neck's embedding within the manifest's
//! tolerances, on Flex and on Burn's wgpu device (MobileSAM's TinyViT likewise); the ViT-B parameter tree equals the official checkpoint's image-encoder keys.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use std::collections::BTreeMap;

use burn::prelude::*;
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::assert_close;
use deltavla_kernels::testing::fixtures::{as_usize, checkpoint_listing, Consumer, Manifest};
use deltavla_models::Checkpoint;
use deltavla_models::{SamVit, SamVitConfig};
use serde_json::Value;

/// The parity run reads the weights and every tensor; the key-handling test only the weights.
const SAM_VIT: Consumer = Consumer {
    fixture: "sam_vit_tiny",
    files: &["weights", "io"],
    tensors: &["*"],
};
const SAM_VIT_WEIGHTS: Consumer = Consumer {
    fixture: "sam_vit_tiny",
    files: &["weights"],
    tensors: &[],
};

fn tiny_config(args: &Value) -> SamVitConfig {
    let get = |k: &str| as_usize(&args[k], k);
    assert_eq!(args["use_abs_pos"], true);
    assert_eq!(args["use_rel_pos"], true);
    SamVitConfig {
        img_size: get("img_size"),
        patch: get("patch_size"),
        dim: get("embed_dim"),
        depth: get("depth"),
        heads: get("num_heads"),
        mlp_ratio: args["mlp_ratio"].as_f64().expect("mlp_ratio"),
        out_chans: get("out_chans"),
        window: get("window_size"),
        global_blocks: args["global_attn_indexes"]
            .as_array()
            .expect("global_attn_indexes")
            .iter()
            .map(|v| as_usize(v, "global_attn_indexes"))
            .collect(),
    }
}

burn_device_tests! {
    fn sam_vit_parity_blocks_and_embedding(device) { check_sam_vit(device) }
}

fn check_sam_vit(device: Device) {
    let fixture = Manifest::load().fixture(&SAM_VIT);
    let cfg = tiny_config(&fixture.config()["args"]);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open");
    let model = SamVit::from_checkpoint(&checkpoint, &cfg, &device).expect("load");
    let io = fixture.tensors("io");
    let x = io.f32("x");
    let shape: [usize; 4] = x.shape.clone().try_into().expect("4-d");
    let trace = model.trace(Tensor::from_data(TensorData::new(x.data, shape), &device));
    let names = fixture.tensor_names().to_vec();
    let mut compared = 0;
    for name in names {
        if fixture.tensor_meta(&name)["role"] == "input" {
            continue;
        }
        let ours = if name == "embedding" {
            trace.embedding.clone()
        } else {
            let index: usize = name
                .strip_prefix("block")
                .and_then(|r| r.strip_suffix("_out"))
                .and_then(|i| i.parse().ok())
                .unwrap_or_else(|| panic!("{name}: the port does not produce this tensor"));
            trace.blocks[index].clone()
        };
        let expected = io.f32(&name);
        assert_eq!(ours.dims().to_vec(), expected.shape, "{name}: shape");
        let data = ours.into_data().try_into_vec::<f32>().expect("f32");
        assert_close(
            &format!("{name} on {device:?}"),
            &data,
            &expected.data,
            fixture.tolerance(&name),
        );
        compared += 1;
    }
    assert!(
        compared > 0,
        "the manifest lists no output of {}",
        fixture.name
    );
}

type KeyTree = BTreeMap<String, Vec<usize>>;

/// An official checkpoint's key listing (see `checkpoint_listing`): the parsed JSON and its keys and
/// shapes, minus the keys `ignored` says the port leaves out on purpose.
fn official_key_tree(model: &str, ignored: impl Fn(&str) -> bool) -> (Value, KeyTree) {
    let listing = checkpoint_listing(model);
    let tree = (listing.keys.into_iter())
        .filter(|(k, _)| !ignored(k))
        .collect();
    (listing.json, tree)
}

/// Panics with both differences unless the port's tree equals the checkpoint's.
fn assert_same_tree(ours: &KeyTree, theirs: &KeyTree) {
    let only_ours: Vec<_> = ours
        .iter()
        .filter(|(k, s)| theirs.get(*k) != Some(s))
        .collect();
    let only_theirs: Vec<_> = theirs
        .iter()
        .filter(|(k, s)| ours.get(*k) != Some(s))
        .collect();
    assert!(
        only_ours.is_empty() && only_theirs.is_empty(),
        "port only: {only_ours:?}\ncheckpoint only: {only_theirs:?}"
    );
}

#[test]
fn sam_vit_key_tree_matches_official_vit_b() {
    let (json, theirs) = official_key_tree("sam_vit_b_image_encoder", |_| false);
    let ours: KeyTree = SamVit::expected_keys(&SamVitConfig::vit_b(), &Device::flex())
        .into_iter()
        .collect();
    assert_same_tree(&ours, &theirs);
    let params: usize = ours.values().map(|s| s.iter().product::<usize>()).sum();
    assert_eq!(params, as_usize(&json["num_parameters"], "num_parameters"));
}

#[test]
fn sam_vit_checkpoint_prompt_and_mask_keys_are_ignored_but_others_are_not() {
    let fixture = Manifest::load().fixture(&SAM_VIT_WEIGHTS);
    let cfg = tiny_config(&fixture.config()["args"]);
    let mut checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open");
    let extra = checkpoint
        .tensors
        .values()
        .next()
        .expect("a tensor")
        .clone();
    checkpoint
        .tensors
        .insert("prompt_encoder.pe_layer.gaussian".into(), extra.clone());
    checkpoint
        .tensors
        .insert("mask_decoder.iou_token.weight".into(), extra.clone());
    SamVit::from_checkpoint(&checkpoint, &cfg, &Device::flex())
        .expect("prompt/mask keys are ignored");
    checkpoint
        .tensors
        .insert("image_encoder.extra.weight".into(), extra);
    let err = SamVit::from_checkpoint(&checkpoint, &cfg, &Device::flex()).expect_err("stray key");
    assert!(
        err.to_string()
            .contains("unexpected: image_encoder.extra.weight"),
        "{err}"
    );
}

mod tinyvit {
    use super::*;
    use deltavla_models::{tiny_vit_key_is_ignored as is_ignored, TinyVit, TinyVitConfig};

    const TINYVIT: Consumer = Consumer {
        fixture: "mobilesam_tinyvit_tiny",
        files: &["weights", "io"],
        tensors: &["*"],
    };

    fn four(args: &Value, k: &str) -> [usize; 4] {
        let v: Vec<usize> = args[k]
            .as_array()
            .expect(k)
            .iter()
            .map(|d| as_usize(d, k))
            .collect();
        [v[0], v[1], v[2], v[3]]
    }

    fn tiny_config(fixture: &deltavla_kernels::testing::fixtures::Fixture) -> TinyVitConfig {
        let args = &fixture.config()["args"];
        // The neck width is in the manifest's neck description: "Conv2d(320, N, 1, ...".
        let neck_text = fixture.config()["neck"].as_str().expect("neck");
        let neck: usize = neck_text
            .split("Conv2d(")
            .nth(1)
            .and_then(|rest| rest.split(',').nth(1))
            .and_then(|n| n.trim().parse().ok())
            .expect("neck width");
        TinyVitConfig {
            img_size: as_usize(&args["img_size"], "img_size"),
            embed_dims: four(args, "embed_dims"),
            depths: four(args, "depths"),
            num_heads: four(args, "num_heads"),
            window_sizes: four(args, "window_sizes"),
            mlp_ratio: args["mlp_ratio"].as_f64().expect("mlp_ratio"),
            mbconv_expand_ratio: args["mbconv_expand_ratio"]
                .as_f64()
                .expect("mbconv_expand_ratio"),
            local_conv_size: as_usize(&args["local_conv_size"], "local_conv_size"),
            neck,
        }
    }

    burn_device_tests! {
        fn tinyvit_parity_stages_and_embedding(device) { check_tinyvit(device) }
    }

    fn check_tinyvit(device: Device) {
        let fixture = Manifest::load().fixture(&TINYVIT);
        let cfg = tiny_config(&fixture);
        let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open");
        let model = TinyVit::from_checkpoint(&checkpoint, &cfg, &device).expect("load");
        let io = fixture.tensors("io");
        let x = io.f32("x");
        let shape: [usize; 4] = x.shape.clone().try_into().expect("4-d");
        let trace = model.trace(Tensor::from_data(TensorData::new(x.data, shape), &device));
        let names = fixture.tensor_names().to_vec();
        let mut compared = 0;
        for name in names {
            if fixture.tensor_meta(&name)["role"] == "input" {
                continue;
            }
            let (dims, data): (Vec<usize>, Vec<f32>) = match name.as_str() {
                "patch_embed_out" => (
                    trace.patch_embed.dims().to_vec(),
                    trace.patch_embed.to_data().try_into_vec().expect("f32"),
                ),
                "embedding" => (
                    trace.embedding.dims().to_vec(),
                    trace.embedding.to_data().try_into_vec().expect("f32"),
                ),
                other => {
                    let index: usize = other
                        .strip_prefix("layer")
                        .and_then(|r| r.strip_suffix("_out"))
                        .and_then(|i| i.parse().ok())
                        .unwrap_or_else(|| {
                            panic!("{other}: the port does not produce this tensor")
                        });
                    let t = &trace.layers[index];
                    (t.dims().to_vec(), t.to_data().try_into_vec().expect("f32"))
                }
            };
            let expected = io.f32(&name);
            assert_eq!(dims, expected.shape, "{name}: shape");
            assert_close(
                &format!("{name} on {device:?}"),
                &data,
                &expected.data,
                fixture.tolerance(&name),
            );
            compared += 1;
        }
        assert!(
            compared > 0,
            "the manifest lists no output of {}",
            fixture.name
        );
    }

    #[test]
    fn tinyvit_key_tree_matches_official_mobile_sam() {
        let (json, theirs) = official_key_tree("mobile_sam_image_encoder", is_ignored);
        let ours: BTreeMap<String, Vec<usize>> =
            TinyVit::expected_keys(&TinyVitConfig::mobile_sam(), &Device::flex())
                .into_iter()
                .collect();
        assert_same_tree(&ours, &theirs);
        // Only the classification head was left out.
        let ignored = json["keys"]
            .as_object()
            .expect("keys")
            .keys()
            .filter(|k| is_ignored(k))
            .count();
        assert_eq!(ignored, 4);
    }
}
