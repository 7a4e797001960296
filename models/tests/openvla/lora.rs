//! LoRA on OpenVLA (`openvla_tiny` fixture weights): step 0 of the adapted model equals the base model bit
//! for bit; only adapter parameters receive gradients; merged weights reproduce the adapted model; PEFT-layout
//! adapter directories written by numpy + safetensors load strictly; `write_merged` changes only the adapted
//! weights of a sharded bf16 directory, checked by numpy.

use crate::common::{inputs, tiny_config, values, INPUTS};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::fixtures::{Fixture, Manifest};
use deltavla_kernels::testing::{assert_close, Tolerance};
use deltavla_models::{Checkpoint, LoraConfig, OpenVla};

fn adapted_on(fixture: &Fixture, device: &Device) -> (OpenVla, OpenVla) {
    let cfg = tiny_config(fixture);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open");
    let base = OpenVla::from_store(&checkpoint, &cfg, device).expect("load");
    let lora = LoraConfig {
        rank: 4,
        alpha: 8.0,
        seed: 11,
    };
    (base.clone(), base.attach_lora(&lora))
}

fn check_lora(device: &Device) {
    let fixture = Manifest::load().fixture(&INPUTS);
    let (base, adapted) = adapted_on(&fixture, device);
    let (pixels, ids) = inputs(&fixture, device);
    // Step 0: B = 0, so the adapted model computes exactly the base model's logits.
    let a = values(&base.trace(pixels.clone(), &ids).unwrap().logits);
    let b = values(&adapted.trace(pixels.clone(), &ids).unwrap().logits);
    assert_eq!(
        a, b,
        "step 0 of the adapted model differs from the base model"
    );
    // Only adapter parameters get gradients (B's are non-zero at step 0 since A is not; A's are zero
    // because B is): train on autodiff and check which parameters appear.
    let ad = device.clone().autodiff();
    let (_, model) = adapted_on(&fixture, &ad);
    let linears = model.linears();
    assert!(linears.iter().all(|l| l.adapter().is_some()));
    let adapter_ids: Vec<_> = linears
        .iter()
        .flat_map(|l| l.adapter().unwrap().param_ids())
        .collect();
    let (pixels_ad, _) = inputs(&fixture, &ad);
    let loss = model
        .trace(pixels_ad, &ids)
        .unwrap()
        .logits
        .powi_scalar(2)
        .mean();
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let mut ids_with_grads = Vec::new();
    struct Collect<'a> {
        grads: &'a GradientsParams,
        found: &'a mut Vec<burn::module::ParamId>,
        total: usize,
    }
    impl burn::module::ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            self.total += 1;
            if self.grads.get::<D>(param.id).is_some() {
                self.found.push(param.id);
            }
        }
    }
    let mut visitor = Collect {
        grads: &grads,
        found: &mut ids_with_grads,
        total: 0,
    };
    model.visit(&mut visitor);
    let total = visitor.total;
    assert!(total > adapter_ids.len(), "the model has base parameters");
    assert!(
        !ids_with_grads.is_empty(),
        "no parameter received a gradient"
    );
    let base_with_grads = (ids_with_grads.iter())
        .filter(|id| !adapter_ids.contains(id))
        .count();
    assert_eq!(
        base_with_grads,
        0,
        "base parameters received gradients ({total} parameters, {} adapter tensors)",
        adapter_ids.len()
    );
    // B of every adapter receives a gradient.
    for l in &linears {
        let [_, b_id] = l.adapter().unwrap().param_ids();
        assert!(
            ids_with_grads.contains(&b_id),
            "{}: B has no gradient",
            l.key()
        );
    }
}

burn_device_tests! {
    fn openvla_lora_step_zero_and_gradients(device) {
        check_lora(&device);
    }
}

#[test]
fn openvla_lora_merged_weights_reproduce_the_adapted_model() {
    let fixture = Manifest::load().fixture(&INPUTS);
    let device = Device::flex();
    let (base, mut adapted) = adapted_on(&fixture, &device);
    // Give every adapter a non-zero B, as training would.
    for (i, linear) in adapted.linears_mut().into_iter().enumerate() {
        let (a, b) = linear.adapter().unwrap().tensors();
        let scale = linear.adapter().unwrap().scale();
        let b = Tensor::<2>::ones(b.dims(), &device).mul_scalar(0.01 * (1 + i % 5) as f64);
        linear.set_adapter(a, b, scale);
    }
    let (pixels, ids) = inputs(&fixture, &device);
    let expected = values(&adapted.trace(pixels.clone(), &ids).unwrap().logits).1;
    let changed = values(&base.trace(pixels.clone(), &ids).unwrap().logits).1;
    assert_ne!(expected, changed, "the adapters change the output");
    // The merged checkpoint: every adapted weight replaced by W + (α/r)·BA, all other tensors as stored.
    let cfg = tiny_config(&fixture);
    let mut merged = Checkpoint::open(&fixture.file("weights")).expect("open");
    for linear in adapted.linears() {
        let w = linear.merged_weight();
        let (shape, data) = values(&w);
        let entry = merged
            .tensors
            .get_mut(&format!("{}.weight", linear.key()))
            .unwrap();
        assert_eq!(entry.shape, shape);
        entry.values = data;
    }
    let merged_model = OpenVla::from_store(&merged, &cfg, &device).expect("merged");
    let got = values(&merged_model.trace(pixels, &ids).unwrap().logits).1;
    assert_close(
        "merged vs adapted logits",
        &got,
        &expected,
        Tolerance {
            max_abs: 1e-4,
            max_rel: 1e-4,
        },
    );
}

/// Gives every adapter of `model` a non-zero B, as training would.
fn trained(mut model: OpenVla, device: &Device) -> OpenVla {
    for (i, linear) in model.linears_mut().into_iter().enumerate() {
        let adapter = linear.adapter().unwrap();
        let (a, b) = adapter.tensors();
        let scale = adapter.scale();
        let b = Tensor::<2>::ones(b.dims(), device).mul_scalar(0.003 * (1 + i % 7) as f64);
        linear.set_adapter(a, b, scale);
    }
    model
}

fn run_script(script: &str, args: &[&std::path::Path], extra: &[&str]) -> String {
    let python = crate::common::python_with(&["safetensors", "ml_dtypes", "numpy"]).unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/python")
        .join(script);
    let out = std::process::Command::new(python)
        .arg(path)
        .args(args)
        .args(extra)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn openvla_lora_adapter_directories_round_trip_and_load_strictly() {
    if crate::common::python_with(&["safetensors", "ml_dtypes", "numpy"]).is_none() {
        return;
    }
    let fixture = Manifest::load().fixture(&INPUTS);
    let device = Device::flex();
    let (base, adapted) = adapted_on(&fixture, &device);
    let adapted = trained(adapted, &device);
    let (pixels, ids) = inputs(&fixture, &device);
    let logits = |m: &OpenVla| values(&m.trace(pixels.clone(), &ids).unwrap().logits).1;
    let dir = crate::common::scratch("lora-files");
    // Ours, saved and read back: the same adapted model bit for bit.
    let ours = dir.join("ours");
    let cfg = LoraConfig {
        rank: 4,
        alpha: 8.0,
        seed: 11,
    };
    deltavla_models::save_adapters(&adapted.linears(), &cfg, &ours).unwrap();
    let (reloaded, read_cfg) = base.clone().load_lora(&ours).unwrap();
    assert_eq!(read_cfg, cfg);
    assert_same("adapters read back", &logits(&reloaded), &logits(&adapted));
    // A PEFT directory written by numpy + safetensors, with adapters for every linear layer of the
    // checkpoint, the never-computed ones included (as PEFT's all-linear saves them).
    let shards = dir.join("f32");
    assert!(crate::common::sharded(
        &fixture.file("weights"),
        &shards,
        "f32",
        2
    ));
    let peft = dir.join("peft");
    let count: usize = run_script(
        "make_peft_adapters.py",
        &[&shards, &peft],
        &["--rank", "3", "--alpha", "6"],
    )
    .parse()
    .unwrap();
    assert!(
        count > base.linears().len(),
        "the file also adapts unused layers"
    );
    let (from_peft, peft_cfg) = base.clone().load_lora(&peft).unwrap();
    assert_eq!((peft_cfg.rank, peft_cfg.alpha), (3, 6.0));
    assert_ne!(
        logits(&from_peft),
        logits(&base),
        "the PEFT adapters change the output"
    );
    // A rank that disagrees with the tensors: every layer reported, naming the file.
    let config_path = peft.join(deltavla_models::ADAPTER_CONFIG);
    let mut config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&config_path).unwrap()).unwrap();
    config["r"] = serde_json::json!(2);
    std::fs::write(&config_path, config.to_string()).unwrap();
    let err = base
        .clone()
        .load_lora(&peft)
        .expect_err("wrong rank")
        .to_string();
    assert!(
        err.contains("adapter_model.safetensors") && err.contains("mis-shaped"),
        "{err}"
    );
    // Adapters for a layer the model does not have.
    let missing = dir.join("missing");
    let err = base
        .load_lora(&missing)
        .expect_err("no directory")
        .to_string();
    assert!(err.contains("adapter_config.json"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn openvla_lora_merge_rewrites_only_the_adapted_weights() {
    if crate::common::python_with(&["safetensors", "ml_dtypes", "numpy"]).is_none() {
        return;
    }
    let fixture = Manifest::load().fixture(&INPUTS);
    let cfg = tiny_config(&fixture);
    let device = Device::flex();
    let dir = crate::common::scratch("lora-merge");
    for dtype in ["bf16", "f32"] {
        let base_dir = dir.join(format!("base-{dtype}"));
        assert!(crate::common::sharded(
            &fixture.file("weights"),
            &base_dir,
            dtype,
            3
        ));
        let peft = dir.join(format!("peft-{dtype}"));
        let count: usize = run_script(
            "make_peft_adapters.py",
            &[&base_dir, &peft],
            &["--seed", "5"],
        )
        .parse()
        .unwrap();
        let merged_dir = dir.join(format!("merged-{dtype}"));
        let base = deltavla_models::HfCheckpoint::open(&base_dir).unwrap();
        let report = deltavla_models::write_merged(&base, &peft, &merged_dir, &device).unwrap();
        assert_eq!(report.merged_tensors, count);
        // numpy's merge, rounded to the stored dtype, against ours; every other tensor byte-identical.
        let summary: serde_json::Value = serde_json::from_str(&run_script(
            "check_lora_merge.py",
            &[&base_dir, &peft, &merged_dir],
            &[],
        ))
        .unwrap();
        assert_eq!(summary["adapted"].as_u64(), Some(count as u64), "{summary}");
        assert!(summary["unchanged"].as_u64().unwrap() > 0, "{summary}");
        if dtype == "f32" {
            // The merged model computes what the base model with the adapters computes.
            let (pixels, ids) = inputs(&fixture, &device);
            let merged = deltavla_models::HfCheckpoint::open(&merged_dir).unwrap();
            let merged_model = OpenVla::from_store(&merged, &cfg, &device).unwrap();
            let base_model = OpenVla::from_store(&base, &cfg, &device).unwrap();
            let (adapted, _) = base_model.load_lora(&peft).unwrap();
            let want = values(&adapted.trace(pixels.clone(), &ids).unwrap().logits).1;
            let got = values(&merged_model.trace(pixels, &ids).unwrap().logits).1;
            assert_close(
                "merged vs adapted",
                &got,
                &want,
                Tolerance {
                    max_abs: 1e-4,
                    max_rel: 1e-4,
                },
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bit-for-bit equality, reported by the first differing element and the largest difference.
fn assert_same(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let first = got
        .iter()
        .zip(want)
        .position(|(a, b)| a.to_bits() != b.to_bits() && a != b);
    if let Some(i) = first {
        let max = got
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        panic!(
            "{what}: element {i} is {} instead of {} (largest difference {max})",
            got[i], want[i]
        );
    }
}
