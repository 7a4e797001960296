//! Parity of the VQ nearest-code kernel and the VQ-VAE training pieces with the fixture (assignments exact,
//! including the constructed ties), on both engines; everything read from manifest.json.

use deltavla_kernels::engine_tests;
use deltavla_kernels::testing::assert_close;
use deltavla_kernels::testing::fixtures::Manifest;
use deltavla_kernels::vq::{
    codebook_usage, ema_update, vq_gradients, vq_losses, EmaState, VqNearest,
};
use deltavla_kernels::Engine;

fn check(engine: Engine<'_>) {
    let fixture = Manifest::load().fixture("vq_nearest_code");
    let io = fixture.tensors("io");
    let (n, d, k) = (
        fixture.config_usize("N"),
        fixture.config_usize("D"),
        fixture.config_usize("K"),
    );
    let config = fixture.config();
    let number = |key: &str| {
        config[key]
            .as_f64()
            .unwrap_or_else(|| panic!("config.{key}")) as f32
    };
    let (beta, decay, eps) = (number("beta"), number("decay"), number("eps"));
    let (z, codebook) = (io.f32("z").data, io.f32("codebook").data);
    let on = |t: &str| format!("{t} on {}", engine.name());

    let nearest = VqNearest {
        rows: n,
        codes: k,
        dim: d,
    }
    .run(engine, &z, &codebook, true)
    .unwrap();
    assert_close(
        &on("distances"),
        nearest.distances.as_ref().unwrap(),
        &io.f32("distances").data,
        fixture.tolerance("distances"),
    );
    let expected: Vec<u32> = io.i64("indices").data.iter().map(|&i| i as u32).collect();
    assert_eq!(nearest.indices, expected, "{}", on("indices"));
    assert_close(
        &on("quantized"),
        &nearest.quantized,
        &io.f32("quantized").data,
        fixture.tolerance("quantized"),
    );
    // The constructed ties go to the lower code.
    for tie in config["ties"]["rows"].as_array().into_iter().flatten() {
        let row = tie["row"].as_u64().unwrap() as usize;
        assert_eq!(
            u64::from(nearest.indices[row]),
            tie["codes"][0].as_u64().unwrap(),
            "tie row {row}"
        );
    }

    let losses = vq_losses(&z, &nearest.quantized, beta);
    assert_close(
        "codebook_loss",
        &[losses.codebook],
        &io.f32("codebook_loss").data,
        fixture.tolerance("codebook_loss"),
    );
    assert_close(
        "commitment_loss",
        &[losses.commitment],
        &io.f32("commitment_loss").data,
        fixture.tolerance("commitment_loss"),
    );
    assert_close(
        "loss_vq",
        &[losses.total],
        &io.f32("loss_vq").data,
        fixture.tolerance("loss_vq"),
    );

    let g = io.f32("g").data;
    let grads = vq_gradients(&z, &codebook, &nearest.indices, &g, d, beta);
    for (name, values) in [
        ("grad_z_downstream", &grads.z_downstream),
        ("grad_codebook_downstream", &grads.codebook_downstream),
        ("grad_z_total", &grads.z_total),
        ("grad_codebook_total", &grads.codebook_total),
    ] {
        assert_close(name, values, &io.f32(name).data, fixture.tolerance(name));
    }

    let mut state = EmaState {
        cluster_size: io.f32("ema_cluster_size_init").data,
        embed_avg: io.f32("ema_embed_avg_init").data,
    };
    let (counts, sums, new_codebook) = ema_update(&mut state, &z, &nearest.indices, d, decay, eps);
    let expected_counts: Vec<u64> = io
        .i64("ema_counts")
        .data
        .iter()
        .map(|&c| c as u64)
        .collect();
    assert_eq!(counts, expected_counts);
    assert_close(
        "ema_embed_sum",
        &sums,
        &io.f32("ema_embed_sum").data,
        fixture.tolerance("ema_embed_sum"),
    );
    assert_close(
        "ema_cluster_size_new",
        &state.cluster_size,
        &io.f32("ema_cluster_size_new").data,
        fixture.tolerance("ema_cluster_size_new"),
    );
    assert_close(
        "ema_embed_avg_new",
        &state.embed_avg,
        &io.f32("ema_embed_avg_new").data,
        fixture.tolerance("ema_embed_avg_new"),
    );
    assert_close(
        "ema_codebook_new",
        &new_codebook,
        &io.f32("ema_codebook_new").data,
        fixture.tolerance("ema_codebook_new"),
    );

    let usage = codebook_usage(&nearest.indices, k);
    assert_eq!(
        usage.counts[k - 1],
        0,
        "code {} is far away and unused",
        k - 1
    );
    assert_eq!(usage.used, k - 1);
}

engine_tests! {
    fn vq_nearest_code_parity(engine) { check(engine) }
}

#[test]
fn engines_agree_vq_with_a_large_codebook() {
    // K = 512 streams the codebook through workgroup memory in 16 chunks.
    let (n, k, d) = (700, 512, 32);
    let value =
        |i: usize, salt: usize| (((i * 2654435761 + salt * 40503) % 1000) as f32 / 250.0) - 2.0;
    let z: Vec<f32> = (0..n * d).map(|i| value(i, 1)).collect();
    let codebook: Vec<f32> = (0..k * d).map(|i| value(i, 7)).collect();
    let vq = VqNearest {
        rows: n,
        codes: k,
        dim: d,
    };
    let cpu = vq.run(Engine::CpuReference, &z, &codebook, false).unwrap();
    let gpu = vq
        .run(
            Engine::Wgpu(deltavla_kernels::testing::shared_gpu()),
            &z,
            &codebook,
            false,
        )
        .unwrap();
    // Rows whose two best codes are closer than the f32 error of the norm expansion may differ; none here.
    assert_eq!(cpu.indices, gpu.indices);
    assert_eq!(cpu.quantized, gpu.quantized);
    assert!(
        vq.run(Engine::CpuReference, &z[..10], &codebook, false)
            .is_err(),
        "mismatched sizes are rejected"
    );
}
