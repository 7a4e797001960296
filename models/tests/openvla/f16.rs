//! The frozen pretrained weights stored as f16 (`OpenVla::store_frozen_as`), on Flex and on Burn's wgpu
//! device: every stored value is the f32 weight rounded to nearest f16 (checked against the `half` crate),
//! the model still matches OpenVLA's own outputs within an f16 tolerance, and LoRA trains over the f16
//! base: gradients reach the adapters (close to the f32 model's) and no base tensor.

use crate::common::{compare_traced, inputs, tiny_config, values, INPUTS};
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::{DType, FloatDType};
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::fixtures::{Consumer, Manifest};
use deltavla_models::{Checkpoint, LoraConfig, OpenVla};

/// The fixture's inputs and every traced tensor (the manifest names which; each must be one the port traces).
const F16: Consumer = Consumer {
    fixture: "openvla_tiny",
    files: &["weights", "io"],
    tensors: &[
        "pixel_values",
        "input_ids",
        "dino_*",
        "siglip_*",
        "projector_*",
        "llm_*",
        "logits",
    ],
};

/// The f16 tolerance, stated once for every traced tensor: the largest error may be 2 % of the
/// reference's largest magnitude, the mean error 0.2 % of it. Rounding a weight to f16 changes it by at most
/// 2⁻¹¹ relative; the products that run in f16 round their inputs the same way, so each layer adds errors
/// of that order, and the fixture's few layers stay well inside these bounds.
fn assert_f16_close(name: &str, ours: &[f32], reference: &[f32]) {
    assert_eq!(ours.len(), reference.len(), "{name}: length");
    let scale = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
    let errors: Vec<f32> = ours
        .iter()
        .zip(reference)
        .map(|(a, b)| (a - b).abs())
        .collect();
    let max = errors.iter().fold(0f32, |m, &e| m.max(e));
    let mean = errors.iter().sum::<f32>() / errors.len().max(1) as f32;
    assert!(ours.iter().all(|v| v.is_finite()), "{name}: not finite");
    assert!(
        max <= 0.02 * scale && mean <= 0.002 * scale,
        "{name}: max error {max:e}, mean {mean:e}, reference scale {scale:e}"
    );
}

fn check_f16_weights(device: &Device) {
    if !device.supports_dtype(DType::F16) {
        assert!(
            std::env::var("CI").is_err(),
            "{device:?} has no f16 support (CI must test it)"
        );
        return;
    }
    let fixture = Manifest::load().fixture(&F16);
    let cfg = tiny_config(&fixture);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open weights");
    let full = OpenVla::from_store(&checkpoint, &cfg, device).expect("load");
    let half = full.clone().store_frozen_as(FloatDType::F16);
    // Every linear layer's base is stored as f16, each value the f32 one rounded to nearest.
    let (full_linears, half_linears) = (full.linears(), half.linears());
    assert_eq!(full_linears.len(), half_linears.len());
    for (f, h) in full_linears.iter().zip(&half_linears) {
        assert_eq!(h.base_dtype(), DType::F16, "{}", h.key());
        let expected: Vec<f32> = values(&f.merged_weight())
            .1
            .iter()
            .map(|&v| half::f16::from_f32(v).to_f32())
            .collect();
        assert_eq!(values(&h.merged_weight()).1, expected, "{}", h.key());
    }
    // Every traced tensor the manifest lists against OpenVLA's own (f32) outputs.
    let (pixels, ids) = inputs(&fixture, device);
    let trace = half.trace(pixels, &ids).expect("trace");
    compare_traced(&fixture, &trace, |name, ours, reference| {
        assert_f16_close(&format!("{name} on {device:?}"), ours, reference)
    });
}

fn check_lora_over_f16(device: &Device) {
    if !device.supports_dtype(DType::F16) {
        assert!(
            std::env::var("CI").is_err(),
            "{device:?} has no f16 support"
        );
        return;
    }
    let fixture = Manifest::load().fixture(&INPUTS);
    let cfg = tiny_config(&fixture);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).expect("open weights");
    let ad = device.clone().autodiff();
    let lora = LoraConfig {
        rank: 4,
        alpha: 8.0,
        seed: 5,
    };
    let adapted = OpenVla::from_store(&checkpoint, &cfg, &ad)
        .expect("load")
        .attach_lora(&lora);
    let half = adapted.clone().store_frozen_as(FloatDType::F16);
    let (pixels, ids) = inputs(&fixture, &ad);
    let b_grads = |model: &OpenVla| -> Vec<Vec<f32>> {
        let loss = model
            .trace(pixels.clone(), &ids)
            .unwrap()
            .logits
            .powi_scalar(2)
            .mean();
        let grads = GradientsParams::from_grads(loss.backward(), model);
        // No base tensor (f16, frozen) receives a gradient.
        let adapters: Vec<_> = model
            .linears()
            .iter()
            .flat_map(|l| l.adapter().unwrap().param_ids())
            .collect();
        struct BaseGrads<'a> {
            grads: &'a GradientsParams,
            adapters: &'a [burn::module::ParamId],
            found: usize,
        }
        impl burn::module::ModuleVisitor for BaseGrads<'_> {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                if !self.adapters.contains(&param.id) && self.grads.get::<D>(param.id).is_some() {
                    self.found += 1;
                }
            }
        }
        let mut base = BaseGrads {
            grads: &grads,
            adapters: &adapters,
            found: 0,
        };
        model.visit(&mut base);
        assert_eq!(base.found, 0, "base tensors received gradients");
        model
            .linears()
            .iter()
            .map(|l| {
                let id = l.adapter().unwrap().param_ids()[1];
                let g = grads
                    .get::<2>(id)
                    .unwrap_or_else(|| panic!("{}: B has no gradient", l.key()));
                values(&g).1
            })
            .collect()
    };
    let reference = b_grads(&adapted);
    let ours = b_grads(&half);
    for ((l, a), b) in half.linears().iter().zip(&ours).zip(&reference) {
        assert_f16_close(&format!("dL/dB of {}", l.key()), a, b);
    }
}

burn_device_tests! {
    fn openvla_f16_weights_parity(device) {
        check_f16_weights(&device);
    }
    fn openvla_lora_trains_over_f16_weights(device) {
        check_lora_over_f16(&device);
    }
}
