//! PWKE inside OpenVLA's pretrained featurizers (`openvla_tiny` fixture weights, both featurizers, on Flex
//! and on Burn's wgpu device): without knowledge tokens the sequence is the featurizer's own; region
//! tokens never see world tokens (Eq. 2) unless the ablation lifts the mask; FiLM with γ = β = 0 is the
//! identity; FFN-W starts as the pretrained MLP; only PWKE's additions receive gradients when the
//! pretrained encoder is frozen.

use crate::common::{inputs, tiny_config, values, INPUTS};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::fixtures::Manifest;
use deltavla_kernels::testing::{assert_close, Tolerance};
use deltavla_models::{Checkpoint, PwkeTokens, PwkeVit, TimmVit, TimmVitConfig, WeightSource};

const PREFIXES: [&str; 2] = [
    "vision_backbone.featurizer",
    "vision_backbone.fused_featurizer",
];

/// Both featurizers of the fixture checkpoint (optionally cut to `depth` blocks), with the picture each
/// one reads (channels 0–2 and 3–5 of pixel_values).
fn featurizers(device: &Device, depth: Option<usize>) -> Vec<(TimmVit, TimmVitConfig, Tensor<4>)> {
    let fixture = Manifest::load().fixture(&INPUTS);
    let cfg = tiny_config(&fixture);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).unwrap();
    let (pixels, _) = inputs(&fixture, device);
    let [b, _, h, w] = pixels.dims();
    [cfg.featurizer, cfg.fused_featurizer]
        .into_iter()
        .zip(PREFIXES)
        .enumerate()
        .map(|(i, (vit_cfg, prefix))| {
            let vit_cfg = match depth {
                Some(d) => vit_cfg.clone().with_size(vit_cfg.dim, d, vit_cfg.heads),
                None => vit_cfg,
            };
            let mut ws = WeightSource::new(&checkpoint, device);
            let vit = TimmVit::load(&mut ws, prefix, &vit_cfg);
            let picture = pixels.clone().slice([0..b, 3 * i..3 * i + 3, 0..h, 0..w]);
            (vit, vit_cfg, picture)
        })
        .collect()
}

fn tokens(region: usize, world: usize, bidirectional: bool) -> PwkeTokens {
    PwkeTokens {
        region,
        world,
        init_std: 0.5,
        seed: 3,
        bidirectional,
    }
}

fn check_no_tokens(device: &Device) {
    for (vit, _, picture) in featurizers(device, None) {
        let plain = values(&vit.patch_features(picture.clone())).1;
        let pwke = PwkeVit::attach(vit.clone(), "p", &tokens(0, 0, false));
        let all = pwke.forward_all(picture, None);
        let n = all.dims()[1];
        let patches = values(&all.slice_dim(1, vit.prefix_tokens()..n)).1;
        // The fused masked attention against the plain softmax: f32 rounding only.
        assert_close(
            "PWKE without tokens vs the featurizer",
            &patches,
            &plain,
            Tolerance {
                max_abs: 2e-5,
                max_rel: 1e-5,
            },
        );
    }
}

fn check_mask(device: &Device) {
    // One computed block: a region token's output can depend on world tokens only through attention.
    for (vit, cfg, picture) in featurizers(device, Some(2)) {
        let c = cfg.dim;
        for bidirectional in [false, true] {
            let pwke = PwkeVit::attach(vit.clone(), "p", &tokens(3, 2, bidirectional));
            // Tokens must vary along the channels: LayerNorm maps every constant token to the same value.
            let pattern = |rows: usize, salt: usize| {
                let v: Vec<f32> = (0..rows * c)
                    .map(|i| ((i * 7 + salt * 13) % 11) as f32 / 5.0 - 1.0)
                    .collect();
                Tensor::<2>::from_data(TensorData::new(v, [rows, c]), device)
            };
            let region = pattern(3, 0);
            let run = |salt: usize| {
                let mut model = pwke.clone();
                let world = pattern(2, salt);
                model.set_tokens(region.clone(), world);
                let (r, w) = model.forward(picture.clone(), None);
                (values(&r).1, values(&w).1)
            };
            let (r1, w1) = run(1);
            let (r2, w2) = run(2);
            assert_ne!(w1, w2, "world tokens change their own outputs");
            if bidirectional {
                assert_ne!(r1, r2, "with the ablation region tokens see world tokens");
            } else {
                assert_eq!(r1, r2, "region tokens saw world tokens through the mask");
            }
        }
    }
}

fn check_film(device: &Device) {
    for (vit, cfg, picture) in featurizers(device, None) {
        let pwke = PwkeVit::attach(vit, "p", &tokens(4, 2, false));
        let c = cfg.dim;
        let zero = || Tensor::<3>::zeros([1, 1, c], device);
        let (r0, w0) = pwke.forward(picture.clone(), None);
        let (r1, w1) = pwke.forward(picture.clone(), Some((zero(), zero())));
        assert_eq!(
            values(&r0),
            values(&r1),
            "FiLM with γ = β = 0 changed region tokens"
        );
        assert_eq!(
            values(&w0),
            values(&w1),
            "FiLM with γ = β = 0 changed world tokens"
        );
        let gamma = Tensor::<3>::ones([1, 1, c], device).mul_scalar(0.5);
        let (r2, _) = pwke.forward(picture, Some((gamma, zero())));
        assert_ne!(
            values(&r0),
            values(&r2),
            "FiLM does not reach the region stream"
        );
    }
}

burn_device_tests! {
    fn openvla_pwke_without_tokens_is_the_pretrained_featurizer(device) {
        check_no_tokens(&device);
    }

    fn openvla_pwke_region_tokens_do_not_see_world_tokens(device) {
        check_mask(&device);
    }

    fn openvla_pwke_film_identity_and_effect(device) {
        check_film(&device);
    }
}

#[test]
fn openvla_pwke_trains_only_its_additions_over_a_frozen_featurizer() {
    let device = Device::flex().autodiff();
    for (vit, _, picture) in featurizers(&device, None) {
        let pwke = PwkeVit::attach(vit.no_grad(), "p", &tokens(4, 2, false));
        assert!(!pwke.added_linears().is_empty());
        let token_ids = pwke.token_param_ids();
        let (region, world) = pwke.forward(picture, None);
        let loss = region.powi_scalar(2).mean() + world.powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &pwke);
        struct Collect<'a>(&'a GradientsParams, Vec<burn::module::ParamId>, usize);
        impl burn::module::ModuleVisitor for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                self.2 += 1;
                if self.0.get::<D>(param.id).is_some() {
                    self.1.push(param.id);
                }
            }
        }
        let mut seen = Collect(&grads, Vec::new(), 0);
        pwke.visit(&mut seen);
        // The tokens and FFN-W receive gradients; no pretrained parameter does.
        for id in &token_ids {
            assert!(seen.1.contains(id), "a PWKE token has no gradient");
        }
        struct Ids(Vec<burn::module::ParamId>);
        impl burn::module::ModuleVisitor for Ids {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                self.0.push(param.id);
            }
        }
        let mut pretrained = Ids(Vec::new());
        pwke.vit().visit(&mut pretrained);
        let leaked = seen.1.iter().filter(|id| pretrained.0.contains(id)).count();
        assert_eq!(
            leaked, 0,
            "{leaked} pretrained parameters received gradients"
        );
        assert!(seen.1.len() > token_ids.len(), "FFN-W receives gradients");
        assert!(seen.2 > seen.1.len(), "the frozen encoder has parameters");
    }
}

#[test]
fn openvla_pwke_ffn_w_starts_as_the_pretrained_mlp() {
    let device = Device::flex();
    for (vit, _, _) in featurizers(&device, None) {
        let pwke = PwkeVit::attach(vit, "p", &tokens(1, 1, false));
        let experts = pwke.added_linears();
        let pretrained = pwke.vit().linears();
        // Per block the pretrained linears are qkv, proj, fc1, fc2: FFN-W copies fc1 and fc2.
        assert_eq!(experts.len() * 2, pretrained.len());
        for (i, expert) in experts.iter().enumerate() {
            let source = pretrained[(i / 2) * 4 + 2 + i % 2];
            assert_eq!(
                values(&expert.merged_weight()),
                values(&source.merged_weight()),
                "{}",
                expert.key()
            );
            assert!(expert.key().contains("ffn_w"), "{}", expert.key());
        }
    }
}
