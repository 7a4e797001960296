//! Parity of the VQ nearest-code op and the VQ-VAE training pieces with the fixture (assignments exact,
//! including the constructed ties); everything read from manifest.json. The Burn op and the Burn-level
//! straight-through quantiser (losses and gradients through Autodiff) run on wgpu (our WGSL kernel) and on
//! Flex (plain Burn); the host pieces (f64 reference, losses, gradients, one EMA step, usage) run once.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use burn::tensor::{Device, Tensor, TensorData};
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::fixtures::{Consumer, Manifest};
use deltavla_kernels::testing::{assert_close, host_values};
use deltavla_kernels::vq::{
    codebook_usage, ema_update, nearest_codes, nearest_codes_grouped, vector_quantize,
    vector_quantize_grouped, vq_gradients, vq_losses, EmaState, VqNearest,
};

/// The Burn op and the straight-through quantiser: assignments, losses and gradients.
const ON_BURN: Consumer = Consumer {
    fixture: "vq_nearest_code",
    files: &["io"],
    tensors: &[
        "z",
        "codebook",
        "distances",
        "indices",
        "quantized",
        "codebook_loss",
        "commitment_loss",
        "loss_vq",
        "g",
        "grad_z_*",
        "grad_codebook_*",
    ],
};

/// The host pieces read every tensor: the f64 reference, losses, gradients and the EMA step.
const ON_HOST: Consumer = Consumer {
    fixture: "vq_nearest_code",
    files: &["io"],
    tensors: &["*"],
};

fn check_burn(device: Device) {
    let fixture = Manifest::load().fixture(&ON_BURN);
    let io = fixture.tensors("io");
    let (n, d, k) = (
        fixture.config_usize("N"),
        fixture.config_usize("D"),
        fixture.config_usize("K"),
    );
    let config = fixture.config();
    let beta = config["beta"].as_f64().expect("config.beta");
    let on = |t: &str| format!("{t} on {device:?}");
    let tensor = |name: &str, rows: usize, device: &Device| {
        Tensor::<2>::from_data(TensorData::new(io.f32(name).data, [rows, d]), device)
    };

    let nearest = nearest_codes(
        tensor("z", n, &device),
        tensor("codebook", k, &device),
        true,
    )
    .unwrap();
    assert_close(
        &on("distances"),
        &host_values(nearest.distances.clone().expect("distances asked for")),
        &io.f32("distances").data,
        fixture.tolerance("distances"),
    );
    let indices: Vec<i64> = nearest.indices.clone().try_into_vec_as::<i64>().unwrap();
    assert_eq!(indices, io.i64("indices").data, "{}", on("indices"));
    assert_close(
        &on("quantized"),
        &host_values(nearest.quantized.clone()),
        &io.f32("quantized").data,
        fixture.tolerance("quantized"),
    );
    for tie in config["ties"]["rows"].as_array().into_iter().flatten() {
        let row = tie["row"].as_u64().unwrap() as usize;
        assert_eq!(
            indices[row] as u64,
            tie["codes"][0].as_u64().unwrap(),
            "tie row {row} on {device:?}"
        );
    }

    // Losses and gradients through Autodiff: downstream loss sum(st · g), then + codebook + β · commitment.
    let device = device.clone().autodiff();
    let g = tensor("g", n, &device);
    for (with_vq_loss, z_name, codebook_name) in [
        (false, "grad_z_downstream", "grad_codebook_downstream"),
        (true, "grad_z_total", "grad_codebook_total"),
    ] {
        let z = tensor("z", n, &device).require_grad();
        let codebook = tensor("codebook", k, &device).require_grad();
        let vq = vector_quantize(z.clone(), codebook.clone()).unwrap();
        if with_vq_loss {
            for (name, value) in [
                ("codebook_loss", vq.codebook_loss.clone()),
                ("commitment_loss", vq.commitment_loss.clone()),
                ("loss_vq", vq.loss(beta)),
            ] {
                assert_close(
                    &on(name),
                    &host_values(value),
                    &io.f32(name).data,
                    fixture.tolerance(name),
                );
            }
        }
        let downstream = (vq.straight_through.clone() * g.clone()).sum();
        let loss = if with_vq_loss {
            downstream + vq.loss(beta)
        } else {
            downstream
        };
        let grads = loss.backward();
        assert_close(
            &on(z_name),
            &host_values(z.grad(&grads).expect("z has a gradient")),
            &io.f32(z_name).data,
            fixture.tolerance(z_name),
        );
        // The straight-through path alone gives the codebook no gradient at all.
        let codebook_grad = codebook
            .grad(&grads)
            .map(host_values)
            .unwrap_or_else(|| vec![0.0; k * d]);
        assert_close(
            &on(codebook_name),
            &codebook_grad,
            &io.f32(codebook_name).data,
            fixture.tolerance(codebook_name),
        );
    }
}

burn_device_tests! {
    fn vq_nearest_code_parity(device) { check_burn(device) }
}

#[test]
fn vq_parity_cpu_reference_and_host_training_pieces() {
    let fixture = Manifest::load().fixture(&ON_HOST);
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
    let on = |t: &str| format!("{t} on the cpu reference");

    let nearest = VqNearest {
        rows: n,
        codes: k,
        dim: d,
    }
    .run(&z, &codebook, true)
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

/// The op's code indices as the reference's u32.
fn code_indices(indices: Tensor<1, burn::tensor::Int>) -> Vec<u32> {
    let wide: Vec<i64> = indices.try_into_vec_as::<i64>().unwrap();
    wide.into_iter()
        .map(|i| u32::try_from(i).unwrap())
        .collect()
}

/// K = 512 streams the codebook through workgroup memory in 16 chunks; the op agrees with the reference.
fn large_codebook(device: Device) {
    agrees_with_the_reference(&device, 700, 512, 32);
}

/// A value in [-2, 2) from a hash of (`i`, `salt`): no pattern across rows, so no near-ties between codes.
fn mixed_value(i: usize, salt: u64) -> f32 {
    let h =
        (i as u64 ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    let h = (h ^ (h >> 31)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (h >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0
}

/// The op against the reference at `n` rows, `k` codes of width `d`: indices and quantised rows exactly,
/// distances within the f32 error of the norm expansion.
fn agrees_with_the_reference(device: &Device, n: usize, k: usize, d: usize) {
    let z: Vec<f32> = (0..n * d).map(|i| mixed_value(i, 1)).collect();
    let codebook: Vec<f32> = (0..k * d).map(|i| mixed_value(i, 7)).collect();
    // Rows whose two best codes are closer than the f32 error of the norm expansion could go either way in
    // any f32 implementation; the inputs must have none (a periodic pattern gave gaps of 1e-9).
    for (row, z_row) in z.chunks(d).enumerate() {
        let mut exact: Vec<f64> = codebook
            .chunks(d)
            .map(|code| {
                z_row
                    .iter()
                    .zip(code)
                    .map(|(a, b)| f64::from(a - b).powi(2))
                    .sum()
            })
            .collect();
        exact.sort_by(f64::total_cmp);
        assert!(
            exact[1] - exact[0] > 1e-3,
            "row {row}'s two best codes are {} apart: the test's inputs need a wider gap",
            exact[1] - exact[0]
        );
    }
    let vq = VqNearest {
        rows: n,
        codes: k,
        dim: d,
    };
    let cpu = vq.run(&z, &codebook, true).unwrap();
    let op = nearest_codes(
        Tensor::<2>::from_data(TensorData::new(z.clone(), [n, d]), device),
        Tensor::<2>::from_data(TensorData::new(codebook.clone(), [k, d]), device),
        true,
    )
    .unwrap();
    let indices = code_indices(op.indices);
    assert_eq!(cpu.indices, indices, "indices, N = {n}, K = {k}, D = {d}");
    assert_eq!(cpu.quantized, host_values(op.quantized));
    assert_close(
        &format!("distances, N = {n}, K = {k}, D = {d}"),
        &host_values(op.distances.expect("asked for")),
        &cpu.distances.unwrap(),
        deltavla_kernels::testing::Tolerance {
            max_abs: 1e-3,
            max_rel: 1e-5,
        },
    );
    assert!(
        vq.run(&z[..10], &codebook, false).is_err(),
        "mismatched sizes are rejected"
    );
    let wrong = Tensor::<2>::zeros([4, d + 1], device);
    assert!(nearest_codes(wrong, Tensor::<2>::zeros([k, d], device), false).is_err());
}

burn_device_tests! {
    fn vq_op_agrees_with_the_reference_on_a_large_codebook(device) { large_codebook(device) }
}

/// A codebook that ends in a short chunk (K = 45: 32 codes, then 13, not a whole group of four) at a width
/// that is not a multiple of 4: the codes past the end never win, and no distance is written for them.
fn ragged_codebook(device: Device) {
    agrees_with_the_reference(&device, 300, 45, 13);
}

burn_device_tests! {
    fn vq_op_agrees_with_the_reference_on_a_ragged_codebook(device) { ragged_codebook(device) }
}

/// A codebook of 100,000 codes whose last 64 are the rows themselves, so every row's nearest code lies past
/// the first 64k: lavapipe ends all of a shader invocation's loops once they have run 65,535 iterations
/// together, and one dispatch over all the codes returned codes from the first 64k for every row, silently.
/// The walk is split over dispatches; indices and codes exactly the reference's, distances close.
fn very_large_codebook(device: Device) {
    let (n, k, d) = (64, 100_000, 32);
    let value =
        |i: usize, salt: usize| (((i * 2654435761 + salt * 40503) % 1000) as f32 / 250.0) - 2.0;
    let z: Vec<f32> = (0..n * d).map(|i| value(i, 1)).collect();
    let mut codebook: Vec<f32> = (0..k * d).map(|i| value(i, 7)).collect();
    codebook[(k - n) * d..].copy_from_slice(&z);
    let vq = VqNearest {
        rows: n,
        codes: k,
        dim: d,
    };
    let cpu = vq.run(&z, &codebook, true).unwrap();
    let op = nearest_codes(
        Tensor::<2>::from_data(TensorData::new(z, [n, d]), &device),
        Tensor::<2>::from_data(TensorData::new(codebook, [k, d]), &device),
        true,
    )
    .unwrap();
    let indices = code_indices(op.indices);
    assert_eq!(indices, ((k - n) as u32..k as u32).collect::<Vec<_>>());
    assert_eq!(cpu.indices, indices);
    assert_eq!(cpu.quantized, host_values(op.quantized));
    let distances = op.distances.expect("asked for");
    assert_close(
        "distances to 100,000 codes",
        &host_values(distances),
        &cpu.distances.unwrap(),
        deltavla_kernels::testing::Tolerance {
            max_abs: 1e-3,
            max_rel: 1e-5,
        },
    );
}

burn_device_tests! {
    fn vq_op_finds_codes_past_64k(device) { very_large_codebook(device) }
}

/// Several groups (LWVQ's modalities) in one dispatch: each group's rows are matched against its own
/// codebook only, with indices within it, and give exactly what an ungrouped call on that group gives
/// (indices, quantised rows, squared errors and distances, bit for bit), whose indices agree with the
/// CPU reference's. Row counts that are not a multiple of a workgroup's rows, so groups start
/// mid-grid; D not a multiple of 4.
fn grouped(device: Device) {
    let (groups, n, k, d) = (3, 300, 37, 13);
    // splitmix64 of (salt, i): no two rows or codes alike, so no near-ties between the f32 expansion and
    // the reference (the periodic values of the large-codebook test repeat at this width).
    let value = |i: usize, salt: usize| {
        let mut x = (salt as u64) << 32 ^ i as u64;
        x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
        x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        x ^= x >> 31;
        (x >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0
    };
    let z: Vec<f32> = (0..groups * n * d).map(|i| value(i, 3)).collect();
    let books: Vec<f32> = (0..groups * k * d).map(|i| value(i, 11)).collect();
    let grouped = nearest_codes_grouped(
        Tensor::<3>::from_data(TensorData::new(z.clone(), [groups, n, d]), &device),
        Tensor::<3>::from_data(TensorData::new(books.clone(), [groups, k, d]), &device),
        true,
    )
    .unwrap();
    let indices =
        |t: Tensor<1, burn::tensor::Int>| -> Vec<i64> { t.try_into_vec_as::<i64>().unwrap() };
    let bits = |t: Tensor<2>| -> Vec<u32> { host_values(t).iter().map(|v| v.to_bits()).collect() };
    let (all_indices, all_quantized) = (indices(grouped.indices), bits(grouped.quantized));
    let all_errors: Vec<u32> = host_values(grouped.squared_error)
        .iter()
        .map(|v| v.to_bits())
        .collect();
    let all_distances = bits(grouped.distances.expect("distances were asked for"));
    for g in 0..groups {
        let z_g = z[g * n * d..(g + 1) * n * d].to_vec();
        let book_g = books[g * k * d..(g + 1) * k * d].to_vec();
        let single = nearest_codes(
            Tensor::<2>::from_data(TensorData::new(z_g.clone(), [n, d]), &device),
            Tensor::<2>::from_data(TensorData::new(book_g.clone(), [k, d]), &device),
            true,
        )
        .unwrap();
        let single_indices = indices(single.indices);
        assert_eq!(
            &all_indices[g * n..(g + 1) * n],
            single_indices,
            "group {g} indices"
        );
        assert_eq!(
            &all_quantized[g * n * d..(g + 1) * n * d],
            bits(single.quantized),
            "group {g} rows"
        );
        let errors: Vec<u32> = host_values(single.squared_error)
            .iter()
            .map(|v| v.to_bits())
            .collect();
        assert_eq!(&all_errors[g * n..(g + 1) * n], errors, "group {g} errors");
        assert_eq!(
            &all_distances[g * n * k..(g + 1) * n * k],
            bits(single.distances.unwrap()),
            "group {g} distances"
        );
        let reference = VqNearest {
            rows: n,
            codes: k,
            dim: d,
        }
        .run(&z_g, &book_g, false)
        .unwrap();
        let reference: Vec<i64> = reference.indices.iter().map(|&i| i64::from(i)).collect();
        assert_eq!(
            single_indices, reference,
            "group {g} against the CPU reference"
        );
    }
    // Another codebook count than row groups is an error.
    let err = nearest_codes_grouped(
        Tensor::<3>::zeros([2, 4, d], &device),
        Tensor::<3>::zeros([3, k, d], &device),
        false,
    )
    .unwrap_err();
    assert!(err.to_string().contains("codebooks"), "{err}");
}

/// The grouped straight-through quantisation gives each pair what the ungrouped one gives it: the same
/// indices and straight-through values, losses, and gradients to z and to the pair's own codebook.
fn grouped_straight_through(device: Device) {
    let device = device.autodiff();
    let (n, k, d) = (70, 9, 6);
    let value =
        |i: usize, salt: usize| (((i * 40503 + salt * 2654435761) % 997) as f32 / 300.0) - 1.5;
    let tensor = |rows: usize, salt: usize| {
        Tensor::<2>::from_data(
            TensorData::new(
                (0..rows * d).map(|i| value(i, salt)).collect::<Vec<f32>>(),
                [rows, d],
            ),
            &device,
        )
        .require_grad()
    };
    let pairs: Vec<(Tensor<2>, Tensor<2>)> = (0..3)
        .map(|g| (tensor(n, g + 1), tensor(k, g + 20)))
        .collect();
    let grouped = vector_quantize_grouped(pairs.clone()).unwrap();
    for (g, ((z, book), together)) in pairs.iter().zip(&grouped).enumerate() {
        let (z_alone, book_alone) = (
            Tensor::<2>::from_data(z.to_data(), &device).require_grad(),
            Tensor::<2>::from_data(book.to_data(), &device).require_grad(),
        );
        let alone = vector_quantize(z_alone.clone(), book_alone.clone()).unwrap();
        assert_eq!(
            together.indices.clone().try_into_vec_as::<i64>().unwrap(),
            alone.indices.clone().try_into_vec_as::<i64>().unwrap(),
            "group {g}"
        );
        assert_eq!(
            host_values(together.straight_through.clone()),
            host_values(alone.straight_through.clone())
        );
        let loss = |vq: &deltavla_kernels::vq::VectorQuantized| {
            vq.loss(0.25)
                + (vq.straight_through.clone() * vq.straight_through.clone())
                    .sum()
                    .reshape([1])
        };
        let (grads_together, grads_alone) = (loss(together).backward(), loss(&alone).backward());
        assert_eq!(
            host_values(z.grad(&grads_together).unwrap()),
            host_values(z_alone.grad(&grads_alone).unwrap()),
            "group {g}: dz"
        );
        assert_eq!(
            host_values(book.grad(&grads_together).unwrap()),
            host_values(book_alone.grad(&grads_alone).unwrap()),
            "group {g}: d codebook"
        );
    }
}

burn_device_tests! {
    fn vq_groups_in_one_dispatch_match_separate_calls(device) { grouped(device) }
    fn vq_grouped_straight_through_matches_separate_calls(device) { grouped_straight_through(device) }
}
