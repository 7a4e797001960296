//! CoTracker3's correlation volume (the Burn op: our WGSL kernel on wgpu, the host kernel on Flex; and the
//! plain-Burn formulation on both) against the f64 CPU reference, at sizes no fixture covers: channel counts that leave a partial staging chunk,
//! every radius the kernel takes, several batch elements and frames, support points off every border and
//! exactly on pixels, and more (frame, query) pairs than one grid row holds.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use burn::tensor::{Device, Tensor, TensorData};
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::correlation::{
    correlation_volume, correlation_volume_plain, CorrelationVolume, MAX_CHANNELS, MAX_RADIUS,
};
use deltavla_kernels::testing::{assert_close, host_values, Tolerance};

/// Deterministic values in [-1, 1) from a counter-based hash.
fn values(count: usize, seed: u64) -> Vec<f32> {
    (0..count as u64)
        .map(|i| {
            let mut h = (i ^ seed.rotate_left(17)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            h ^= h >> 31;
            h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
            h ^= h >> 29;
            (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// Query positions spread over and beyond the map: a quarter land exactly on pixels, some lie past each
/// border by more than the radius.
fn centres(spec: &CorrelationVolume, seed: u64) -> Vec<f32> {
    let raw = values(spec.frames() * spec.points * 2, seed);
    raw.chunks(2)
        .enumerate()
        .flat_map(|(k, xy)| {
            let span = |v: f32, size: usize| {
                let margin = spec.radius as f32 + 2.0;
                let p = (v + 1.0) / 2.0 * (size as f32 - 1.0 + 2.0 * margin) - margin;
                if k % 4 == 0 {
                    p.round()
                } else {
                    p
                }
            };
            [span(xy[0], spec.width), span(xy[1], spec.height)]
        })
        .collect()
}

type Op = fn(Tensor<4>, Tensor<3>, Tensor<4>, usize) -> deltavla_kernels::Result<Tensor<3>>;

/// The volume from the op under test, and the reference's.
fn volumes(device: &Device, spec: CorrelationVolume, seed: u64, op: Op) -> (Vec<f32>, Vec<f32>) {
    let map_len = spec.frames() * spec.channels * spec.height * spec.width;
    let support_len = spec.batch * spec.points * spec.channels * spec.patch();
    let (maps, support) = (values(map_len, seed), values(support_len, seed + 1));
    let centres = centres(&spec, seed + 2);
    let expected = spec.run(&maps, &centres, &support).unwrap();

    let maps_t = Tensor::<4>::from_data(
        TensorData::new(
            maps,
            [spec.frames(), spec.channels, spec.height, spec.width],
        ),
        device,
    );
    let centres_t = Tensor::<3>::from_data(
        TensorData::new(centres, [spec.frames(), spec.points, 2]),
        device,
    );
    let support_t = Tensor::<4>::from_data(
        TensorData::new(
            support,
            [spec.batch, spec.points, spec.channels, spec.patch()],
        ),
        device,
    );
    let volume = op(maps_t, centres_t, support_t, spec.radius).unwrap();
    assert_eq!(
        volume.dims(),
        [spec.frames(), spec.points, spec.patch() * spec.patch()]
    );
    (host_values(volume), expected)
}

fn check_with(device: &Device, spec: CorrelationVolume, seed: u64, op: Op, path: &str) {
    let (actual, expected) = volumes(device, spec, seed, op);
    assert_close(
        &format!("correlation volume ({path}) {spec:?} on {device:?}"),
        &actual,
        &expected,
        Tolerance {
            max_abs: 2e-5 * spec.channels as f64,
            max_rel: 1e-5,
        },
    );
}

fn check(device: &Device, spec: CorrelationVolume, seed: u64) {
    check_with(device, spec, seed, correlation_volume, "kernel");
}

fn spec(
    batch: usize,
    frames: usize,
    points: usize,
    channels: usize,
    size: [usize; 2],
    radius: usize,
) -> CorrelationVolume {
    CorrelationVolume {
        batch,
        frames_per_batch: frames,
        points,
        channels,
        height: size[0],
        width: size[1],
        radius,
    }
}

burn_device_tests! {
    fn cotracker_correlation_parity_partial_chunks(device) {
        // 37 channels: one full 32-channel pass and a partial one; 2 batch elements × 3 frames.
        check(&device, spec(2, 3, 5, 37, [7, 10], 3), 11);
    }

    fn cotracker_correlation_parity_every_radius(device) {
        for radius in 0..=MAX_RADIUS {
            check(&device, spec(1, 2, 3, 20, [6, 9], radius), 100 + radius as u64);
        }
    }

    fn cotracker_correlation_parity_one_pixel_maps(device) {
        // A 1 × 1 map: every tap is the same pixel, whatever the position.
        check(&device, spec(3, 1, 2, 5, [1, 1], 2), 7);
    }

    fn cotracker_correlation_parity_plain_burn_formulation(device) {
        for radius in [1, 3] {
            check_with(&device, spec(2, 2, 4, 37, [7, 10], radius), 40 + radius as u64, correlation_volume_plain, "plain Burn");
        }
    }

    fn cotracker_correlation_parity_most_channels(device) {
        // Every invocation walks all MAX_CHANNELS channels: within lavapipe's loop limit (volume.rs).
        check(&device, spec(1, 1, 2, MAX_CHANNELS, [8, 8], MAX_RADIUS), 31);
    }

    fn cotracker_correlation_parity_many_pairs(device) {
        // 70,000 (frame, query) pairs: more workgroups than one grid row takes.
        check(&device, spec(2, 5, 7_000, 1, [2, 3], 1), 23);
    }
}

#[test]
fn cotracker_correlation_host_kernel_bytes_do_not_depend_on_threads() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            volumes(
                &Device::flex(),
                spec(2, 3, 50, 19, [9, 8], 3),
                5,
                correlation_volume,
            )
            .0
        })
    };
    let one = run(1);
    for threads in [2, 3, 5] {
        assert!(
            run(threads)
                .iter()
                .zip(&one)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{threads} threads changed the volume's bytes"
        );
    }
}

#[test]
fn cotracker_correlation_rejects_shapes_that_do_not_fit() {
    let device = Device::flex();
    let zeros3 = |shape: [usize; 3]| Tensor::<3>::zeros(shape, &device);
    let zeros4 = |shape: [usize; 4]| Tensor::<4>::zeros(shape, &device);
    let cases = [
        (
            "frames not a multiple of batch",
            [5, 4, 6, 6],
            [5, 3, 2],
            [2, 3, 4, 9],
            1,
        ),
        (
            "centres for other frames",
            [4, 4, 6, 6],
            [3, 3, 2],
            [2, 3, 4, 9],
            1,
        ),
        (
            "support of another radius",
            [4, 4, 6, 6],
            [4, 3, 2],
            [2, 3, 4, 25],
            1,
        ),
        (
            "support with other channels",
            [4, 4, 6, 6],
            [4, 3, 2],
            [2, 3, 5, 9],
            1,
        ),
        (
            "radius too large",
            [4, 4, 12, 12],
            [4, 3, 2],
            [2, 3, 4, 121],
            5,
        ),
        ("empty maps", [4, 0, 6, 6], [4, 3, 2], [2, 3, 0, 9], 1),
        (
            "too many channels",
            [1, MAX_CHANNELS + 1, 1, 1],
            [1, 1, 2],
            [1, 1, MAX_CHANNELS + 1, 9],
            1,
        ),
    ];
    for (what, maps, centres, support, radius) in cases {
        let result = correlation_volume(zeros4(maps), zeros3(centres), zeros4(support), radius);
        let message = result.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            message.starts_with("correlation_volume:"),
            "{what}: expected a correlation_volume error, got {message:?}"
        );
    }
}
