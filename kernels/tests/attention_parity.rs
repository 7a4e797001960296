//! Parity of the fused masked attention (forward, log-sum-exp, dq, dk, dv) with the float64 PyTorch reference
//! in the golden fixtures, on both engines, for the PWKE and the CV-Atten masks. Everything (shapes, masks,
//! tolerances) is read from manifest.json.

use deltavla_kernels::attention::{AttentionShape, GroupMask, MaskedAttention};
use deltavla_kernels::engine_tests;
use deltavla_kernels::testing::assert_close;
use deltavla_kernels::testing::fixtures::{as_usize, Manifest};
use deltavla_kernels::{Engine, KernelError};

fn check(engine: Engine<'_>, mask_name: &str) {
    let fixture = Manifest::load().fixture("masked_attention");
    let io = fixture.tensors("io");
    let config = fixture.config();
    let (b, h, s, d) = (
        fixture.config_usize("B"),
        fixture.config_usize("H"),
        fixture.config_usize("S"),
        fixture.config_usize("D"),
    );
    let layout = &config["masks"][mask_name];
    let sizes: Vec<usize> = layout["group_sizes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| as_usize(v, "group_sizes"))
        .collect();
    let allowed: Vec<bool> = layout["allowed"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| {
            row.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64() == Some(1))
                .collect::<Vec<_>>()
        })
        .collect();
    let mask = GroupMask::from_sizes(&sizes, allowed).unwrap();
    // The group layout must reproduce the fixture's dense mask exactly.
    let dense = io.bool(&format!("{mask_name}_mask"));
    for i in 0..s {
        for j in 0..s {
            assert_eq!(mask.allows(i, j), dense.data[i * s + j], "mask[{i}][{j}]");
        }
    }
    let attention = MaskedAttention::new(mask, d);
    let shape = AttentionShape {
        batch_heads: b * h,
        seq: s,
        dim: d,
    };
    let (q, k, v, dout) = (
        io.f32("q").data,
        io.f32("k").data,
        io.f32("v").data,
        io.f32("dout").data,
    );
    let (out, lse) = attention.forward(engine, shape, &q, &k, &v).unwrap();
    let name = |t: &str| format!("{mask_name}_{t}");
    let on = |t: &str| format!("{} on {}", name(t), engine.name());
    assert_close(
        &on("out"),
        &out,
        &io.f32(&name("out")).data,
        fixture.tolerance(&name("out")),
    );
    assert_close(
        &on("lse"),
        &lse,
        &io.f32(&name("lse")).data,
        fixture.tolerance(&name("lse")),
    );
    let grads = attention
        .backward(engine, shape, &q, &k, &v, &out, &lse, &dout)
        .unwrap();
    assert_close(
        &on("dq"),
        &grads.dq,
        &io.f32(&name("dq")).data,
        fixture.tolerance(&name("dq")),
    );
    assert_close(
        &on("dk"),
        &grads.dk,
        &io.f32(&name("dk")).data,
        fixture.tolerance(&name("dk")),
    );
    assert_close(
        &on("dv"),
        &grads.dv,
        &io.f32(&name("dv")).data,
        fixture.tolerance(&name("dv")),
    );
}

engine_tests! {
    fn masked_attention_parity_pwke(engine) { check(engine, "pwke") }
    fn masked_attention_parity_cv(engine) { check(engine, "cv") }
}

#[test]
fn tiles_of_forbidden_group_pairs_are_classified_for_skipping() {
    // obs 32, region 32, world 32: region may not see world → the two 16×16 tiles per region-row/world-col
    // block pair are skipped: 4 of 36 tiles.
    let allowed = vec![true, true, true, true, true, false, true, true, true];
    let mask = GroupMask::from_sizes(&[32, 32, 32], allowed).unwrap();
    let classes = mask.tile_classes();
    assert_eq!(classes.len(), 36);
    assert_eq!(classes.iter().filter(|&&c| c == 0).count(), 4);
    assert!((mask.skipped_tile_fraction() - 4.0 / 36.0).abs() < 1e-12);
}

#[test]
fn rows_with_no_allowed_key_are_an_error_not_nan() {
    let err = GroupMask::from_sizes(&[4, 4], vec![true, false, false, false]).unwrap_err();
    assert!(
        matches!(err, KernelError::InvalidInput { .. })
            && err.to_string().contains("no allowed key"),
        "{err}"
    );
    let mask = GroupMask::from_sizes(&[4], vec![true]).unwrap();
    let attention = MaskedAttention::new(mask, 200);
    let shape = AttentionShape {
        batch_heads: 1,
        seq: 4,
        dim: 200,
    };
    let x = vec![0.0; 800];
    assert!(
        attention
            .forward(Engine::CpuReference, shape, &x, &x, &x)
            .is_err(),
        "dim > 128 is rejected"
    );
}
