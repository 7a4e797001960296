//! OpenVLA against OpenVLA's own model class run unchanged at reduced sizes (`openvla_tiny` in
//! `../shared/fixtures`, or `$FIXTURES_DIR`): both featurizers' patches, the projector output, the LM's
//! input embeddings, last hidden state and logits, within the manifest's tolerances, on Flex and on Burn's
//! wgpu device. Also: the full-size config's key tree equals `openvla/openvla-7b`'s listing; a Hugging Face
//! sharded directory (written by the `safetensors` library, bf16 and f32) loads to the same model; bad
//! directories are refused naming the file. (LoRA: `openvla_lora.rs`.)

use std::collections::BTreeMap;
use std::path::Path;

use crate::common::{
    compare_traced, inputs, scratch, sharded, tiny_config, values, INPUTS, PARITY, WEIGHTS,
};
use burn::prelude::*;
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::fixtures::{as_usize, checkpoint_listing, key_tree_diff, Manifest};
use deltavla_kernels::testing::{assert_close, Tolerance};
use deltavla_models::{
    openvla_pixel_values, Checkpoint, HfCheckpoint, OpenVla, OpenVlaConfig, TensorStore,
    WeightError,
};
use serde_json::Value;

fn check_against_reference(device: &Device) {
    let fixture = Manifest::load().fixture(&PARITY);
    let cfg = tiny_config(&fixture);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open weights");
    let model = OpenVla::from_store(&checkpoint, &cfg, device).expect("load");
    let io = fixture.tensors("io");
    // The processor: the stored picture normalised both ways equals the stored pixel_values.
    let image = io.u8("image_u8");
    let [h, w] = [image.shape[0], image.shape[1]];
    let ours =
        openvla_pixel_values(&image.data, h, w, cfg.featurizer.img_size).expect("pixel values");
    let reference = io.f32("pixel_values");
    assert_close(
        "pixel_values",
        &ours,
        &reference.data,
        Tolerance {
            max_abs: 1e-6,
            max_rel: 0.0,
        },
    );
    let (pixels, ids) = inputs(&fixture, device);
    let trace = model.trace(pixels, &ids).expect("trace");
    compare_traced(&fixture, &trace, |name, ours, reference| {
        assert_close(
            &format!("{name} on {device:?}"),
            ours,
            reference,
            fixture.tolerance(name),
        )
    });
}

burn_device_tests! {
    fn openvla_parity_tiny_fixture(device) {
        check_against_reference(&device);
    }
}

type KeyTree = BTreeMap<String, Vec<usize>>;

#[test]
fn openvla_key_tree_matches_official_openvla_7b() {
    let listing = checkpoint_listing("openvla_7b");
    let ours: Vec<(String, Vec<usize>)> =
        OpenVla::expected_keys(&OpenVlaConfig::openvla_7b(), &Device::flex());
    let tree: KeyTree = ours.iter().cloned().collect();
    assert_eq!(tree.len(), ours.len(), "the port asks for a key twice");
    let d = key_tree_diff(&tree, &listing.keys);
    assert!(
        d.is_empty(),
        "openvla_7b: the port's parameter tree differs:\n{d}"
    );
    let manifest = Manifest::load();
    let entry = manifest
        .checkpoint_keys("openvla_7b")
        .expect("listing entry");
    let params: usize = tree.values().map(|s| s.iter().product::<usize>()).sum();
    assert_eq!(params, as_usize(&entry["num_parameters"], "num_parameters"));
    assert_eq!(
        tree.len(),
        as_usize(&entry["num_state_dict_tensors"], "tensors")
    );
}

#[test]
fn openvla_key_tree_of_the_tiny_config_matches_the_fixture_file() {
    let fixture = Manifest::load().fixture(&WEIGHTS);
    let cfg = tiny_config(&fixture);
    let ours: KeyTree = OpenVla::expected_keys(&cfg, &Device::flex())
        .into_iter()
        .collect();
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open");
    let theirs: KeyTree = (checkpoint.tensors.iter())
        .map(|(k, t)| (k.clone(), t.shape.clone()))
        .collect();
    let d = key_tree_diff(&ours, &theirs);
    assert!(d.is_empty(), "tiny config vs fixture weights:\n{d}");
    assert_eq!(
        theirs.len(),
        as_usize(&fixture.json["weights"]["num_tensors"], "num_tensors")
    );
}

#[test]
fn openvla_config_json_of_the_7b_layout_is_read_with_transformers_defaults() {
    // The fields of openvla/openvla-7b's config.json this port reads; `text_config` names only what differs
    // from LlamaConfig's defaults, which are Llama-2-7B's sizes.
    let json: Value = serde_json::json!({
        "arch_specifier": "no-align+fused-gelu-mlp",
        "image_sizes": [224, 224],
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [null, null],
        "use_fused_vision_backbone": true,
        "text_config": {"model_type": "llama", "pad_token_id": 32000, "vocab_size": 32064}
    });
    assert_eq!(
        OpenVlaConfig::from_hf_config(&json).expect("config"),
        OpenVlaConfig::openvla_7b()
    );
    let mut single = json.clone();
    single["use_fused_vision_backbone"] = Value::Bool(false);
    assert!(OpenVlaConfig::from_hf_config(&single).is_err());
    let mut scaled = json.clone();
    scaled["text_config"]["rope_scaling"] = serde_json::json!({"type": "linear", "factor": 2.0});
    let err = OpenVlaConfig::from_hf_config(&scaled).expect_err("rope scaling");
    assert!(err.contains("rope_scaling"), "{err}");
}

#[test]
fn openvla_sharded_directory_loads_like_the_single_file() {
    let fixture = Manifest::load().fixture(&INPUTS);
    let cfg = tiny_config(&fixture);
    let device = Device::flex();
    let single = Checkpoint::open(&fixture.file("weights")).expect("open");
    let dir = scratch("sharded");
    let (f32_dir, bf16_dir) = (dir.join("f32"), dir.join("bf16"));
    if !sharded(&fixture.file("weights"), &f32_dir, "f32", 3)
        || !sharded(&fixture.file("weights"), &bf16_dir, "bf16", 3)
    {
        return;
    }
    // f32 shards: the same tensors bit for bit, so the same outputs bit for bit.
    let f32_store = HfCheckpoint::open(&f32_dir).expect("open f32 shards");
    assert_eq!(f32_store.len(), single.tensors.len());
    assert!(f32_dir.join("model-00003-of-00003.safetensors").is_file());
    let (pixels, ids) = inputs(&fixture, &device);
    let reference = OpenVla::from_store(&single, &cfg, &device).expect("single file");
    let from_shards = OpenVla::from_store(&f32_store, &cfg, &device).expect("f32 shards");
    let a = values(&reference.trace(pixels.clone(), &ids).expect("trace").logits);
    let b = values(
        &from_shards
            .trace(pixels.clone(), &ids)
            .expect("trace")
            .logits,
    );
    assert_eq!(a, b, "logits from f32 shards differ from the single file");
    // bf16 shards (as openvla-7b is stored): every tensor is the f32 one rounded to bf16 (8 significant
    // bits: the rounding error is at most half a unit in the last place, 2^-8 of the value), converted to
    // f32 on reading.
    let bf16_store = HfCheckpoint::open(&bf16_dir).expect("open bf16 shards");
    assert_eq!(
        bf16_store.keys(),
        single.tensors.keys().cloned().collect::<Vec<_>>()
    );
    for (key, t) in &single.tensors {
        assert_eq!(bf16_store.dtype(key), Some("BF16"), "{key}");
        assert_eq!(bf16_store.shape(key).as_ref(), Some(&t.shape), "{key}");
        let read = bf16_store.read(key).expect("read");
        for (r, x) in read.iter().zip(&t.values) {
            assert!(
                (r - x).abs() <= x.abs() * 2f32.powi(-8) + f32::MIN_POSITIVE,
                "{key}: {r} is not {x} rounded to bf16"
            );
        }
    }
    let from_bf16 = OpenVla::from_store(&bf16_store, &cfg, &device).expect("bf16 shards");
    let logits = values(&from_bf16.trace(pixels, &ids).expect("trace").logits).1;
    assert!(logits.iter().all(|x| x.is_finite()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn openvla_bad_sharded_directories_are_refused_naming_the_file() {
    let fixture = Manifest::load().fixture(&WEIGHTS);
    let cfg = tiny_config(&fixture);
    let dir = scratch("bad");
    let good = dir.join("good");
    if !sharded(&fixture.file("weights"), &good, "bf16", 2) {
        return;
    }
    let copy = |name: &str| {
        let to = dir.join(name);
        std::fs::create_dir_all(&to).unwrap();
        for entry in std::fs::read_dir(&good).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
        }
        to
    };
    let index_path = |d: &Path| d.join("model.safetensors.index.json");
    let read_index = |d: &Path| -> Value {
        serde_json::from_slice(&std::fs::read(index_path(d)).unwrap()).unwrap()
    };
    // A shard cut short: the tensor whose bytes are missing is named with the shard.
    let truncated = copy("truncated");
    let last = truncated.join("model-00002-of-00002.safetensors");
    let len = std::fs::metadata(&last).unwrap().len();
    let bytes = std::fs::read(&last).unwrap();
    std::fs::write(&last, &bytes[..(len as usize - 10)]).unwrap();
    let err = HfCheckpoint::open(&truncated).expect_err("truncated shard");
    let text = err.to_string();
    assert!(
        text.contains("model-00002-of-00002.safetensors") && text.contains("outside the file"),
        "{text}"
    );
    // The index maps a key to a shard that does not hold it.
    let lying = copy("lying");
    let mut index = read_index(&lying);
    index["weight_map"]["vision_backbone.featurizer.ghost"] =
        Value::String("model-00001-of-00002.safetensors".into());
    std::fs::write(index_path(&lying), index.to_string()).unwrap();
    let text = HfCheckpoint::open(&lying)
        .expect_err("ghost key")
        .to_string();
    assert!(
        text.contains("vision_backbone.featurizer.ghost") && text.contains("model-00001-of-00002"),
        "{text}"
    );
    // A missing tensor and an extra one: all reported at once by the strict loader, naming the directory.
    let partial = copy("partial");
    let mut index = read_index(&partial);
    let map = index["weight_map"].as_object_mut().unwrap();
    let shard_of_norm = map.get("projector.fc3.bias").unwrap().clone();
    map.remove("projector.fc3.bias");
    std::fs::write(index_path(&partial), index.to_string()).unwrap();
    let err = HfCheckpoint::open(&partial).expect_err("a shard holds an unlisted key");
    assert!(err.to_string().contains("projector.fc3.bias"), "{err}");
    assert!(shard_of_norm.is_string());
    // Not a directory of checkpoints at all.
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let text = HfCheckpoint::open(&empty).expect_err("empty").to_string();
    assert!(
        text.contains("model.safetensors.index.json") && text.contains("empty"),
        "{text}"
    );
    // A model config the checkpoint does not fit: every mismatch listed.
    let store = HfCheckpoint::open(&good).expect("good");
    let mut wrong = cfg.clone();
    wrong.llm.intermediate_size += 1;
    let err = OpenVla::from_store(&store, &wrong, &Device::flex()).expect_err("wrong config");
    assert!(matches!(err, WeightError::Mismatch { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.contains(&good.display().to_string()) && text.contains("mlp.gate_proj.weight"),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
