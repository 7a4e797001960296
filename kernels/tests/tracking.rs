//! The Lucas–Kanade tracker recovers known motion on both engines, and the engines agree.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use deltavla_kernels::engine_tests;
use deltavla_kernels::preprocess::{CotrackerPreprocess, ValueRange};
use deltavla_kernels::testing::shared_gpu;
use deltavla_kernels::tracking::{LucasKanade, Tracks};
use deltavla_kernels::{Engine, FrameBatch, KernelError, PlanarBatch};

const SIZE: usize = 128;

/// A smooth texture (sum of sinusoids) evaluated at continuous coordinates, so a shifted copy is exact.
fn texture(x: f32, y: f32) -> f32 {
    128.0
        + 40.0 * (0.31 * x + 0.2 * y).sin()
        + 30.0 * (0.17 * x - 0.27 * y).cos()
        + 20.0 * (0.41 * y).sin() * (0.23 * x).cos()
}

/// Frame 0 is the texture, frame 1 the texture moved by `shift` (content at p moves to p + shift).
fn shifted_pair(shift: [f32; 2]) -> PlanarBatch {
    let mut frames = PlanarBatch::zeros(2, 3, SIZE, SIZE);
    for (f, offset) in [[0.0, 0.0], shift].iter().enumerate() {
        for y in 0..SIZE {
            for x in 0..SIZE {
                let v = texture(x as f32 - offset[0], y as f32 - offset[1]);
                for c in 0..3 {
                    let i = frames.offset(f, c, y, x);
                    frames.data[i] = v;
                }
            }
        }
    }
    frames
}

fn grid() -> Vec<[f32; 2]> {
    (0..SIZE / 8)
        .flat_map(|gy| (0..SIZE / 8).map(move |gx| [(gx * 8 + 4) as f32, (gy * 8 + 4) as f32]))
        .collect()
}

fn check_recovers_shift(engine: Engine<'_>) {
    let shift = [2.3, -1.7];
    let frames = shifted_pair(shift);
    let queries = grid();
    let tracks = LucasKanade::default()
        .run(engine, &frames, &[(0, 1), (1, 0), (0, 0)], &queries)
        .unwrap();
    assert_eq!(tracks.displacement.len(), 3 * queries.len());
    let mut checked = 0;
    for (k, q) in queries.iter().enumerate() {
        // Points whose coarsest-level window (radius 5 at 1/4 scale = 20 px) stays inside the image.
        if q[0] < 24.0 || q[1] < 24.0 || q[0] > (SIZE - 24) as f32 || q[1] > (SIZE - 24) as f32 {
            continue;
        }
        let forward = tracks.displacement[k];
        let backward = tracks.displacement[queries.len() + k];
        let still = tracks.displacement[2 * queries.len() + k];
        assert!(tracks.visible[k], "point {q:?} should be visible");
        assert!(
            (forward[0] - shift[0]).abs() < 0.05 && (forward[1] - shift[1]).abs() < 0.05,
            "{q:?}: {forward:?}"
        );
        assert!(
            (backward[0] + shift[0]).abs() < 0.05 && (backward[1] + shift[1]).abs() < 0.05,
            "{q:?}: {backward:?}"
        );
        assert!(
            still[0].abs() < 1e-3 && still[1].abs() < 1e-3,
            "{q:?}: {still:?}"
        );
        checked += 1;
    }
    assert!(checked >= 49, "only {checked} interior points");
}

engine_tests! {
    fn lucas_kanade_recovers_a_known_shift(engine) { check_recovers_shift(engine) }
}

/// `lk`'s tracks of a 5.5, 3.25 px shift, both ways, on the CPU reference and on wgpu.
fn on_both_engines(lk: &LucasKanade) -> (Tracks, Tracks) {
    let frames = shifted_pair([5.5, 3.25]);
    let queries = grid();
    let pairs = [(0, 1), (1, 0)];
    let cpu = lk
        .run(Engine::CpuReference, &frames, &pairs, &queries)
        .unwrap();
    let gpu = lk
        .run(Engine::Wgpu(shared_gpu()), &frames, &pairs, &queries)
        .unwrap();
    (cpu, gpu)
}

#[test]
fn engines_agree_lucas_kanade() {
    let (cpu, gpu) = on_both_engines(&LucasKanade::default());
    let mut visibility_differs = 0;
    for i in 0..cpu.displacement.len() {
        if cpu.visible[i] != gpu.visible[i] {
            visibility_differs += 1;
            continue;
        }
        for a in 0..2 {
            let (c, g) = (cpu.displacement[i][a], gpu.displacement[i][a]);
            assert!(
                (c - g).abs() <= 1e-3 + 1e-4 * c.abs(),
                "track {i}: cpu {c} gpu {g}"
            );
        }
    }
    assert!(
        visibility_differs * 100 <= cpu.visible.len(),
        "{visibility_differs} visibility flags differ"
    );
}

/// Tracking frames that still need the resize, with the resize recorded into the tracker's own command
/// batch on the GPU (`run_on_frames`), gives exactly what resizing first and tracking the planes gives:
/// same displacements, visibility and residuals, bit for bit.
fn check_run_on_frames_matches_resize_then_run(engine: Engine<'_>) {
    let (frames, h, w) = (7, 96, 80);
    let pixels = deltavla_kernels::testing::synthetic_frames(frames, h, w, 41);
    let batch = FrameBatch::new("test", frames, h, w, &pixels).unwrap();
    let resize = CotrackerPreprocess {
        height: 64,
        width: 72,
        range: ValueRange::Raw255,
    };
    let pairs: Vec<(u32, u32)> = (0..frames as u32).map(|t| (t, (t + 3).min(6))).collect();
    let queries: Vec<[f32; 2]> = (0..8)
        .flat_map(|gy| (0..9).map(move |gx| [(gx * 8 + 4) as f32, (gy * 8 + 4) as f32]))
        .collect();
    let lk = LucasKanade::default();
    let planes = resize.run(engine, &batch).unwrap();
    let expected = lk.run(engine, &planes, &pairs, &queries).unwrap();
    let got = lk
        .run_on_frames(engine, &resize, &batch, &pairs, &queries)
        .unwrap();
    let bits = |t: &deltavla_kernels::tracking::Tracks| -> Vec<u32> {
        (t.displacement.iter().flatten())
            .chain(&t.residual)
            .map(|v| v.to_bits())
            .collect()
    };
    assert_eq!(got.visible, expected.visible);
    assert_eq!(bits(&got), bits(&expected));
    assert!(
        expected.visible.iter().any(|v| *v),
        "no point is visible: nothing is compared"
    );
}

/// On the GPU only: on the CPU engine `run_on_frames` is `resize.run` followed by `run`, by definition.
#[test]
fn lucas_kanade_on_frames_matches_resize_then_track() {
    check_run_on_frames_matches_resize_then_run(Engine::Wgpu(shared_gpu()))
}

#[test]
fn flat_images_are_not_trackable() {
    let mut frames = PlanarBatch::zeros(2, 3, 32, 32);
    frames.data.iter_mut().for_each(|v| *v = 100.0);
    let tracks = LucasKanade::default()
        .run(
            Engine::Wgpu(shared_gpu()),
            &frames,
            &[(0, 1)],
            &[[16.0, 16.0]],
        )
        .unwrap();
    assert!(!tracks.visible[0]);
}

#[test]
fn bad_tracker_inputs_are_errors() {
    let frames = shifted_pair([0.0, 0.0]);
    let lk = LucasKanade::default();
    let err = lk
        .run(Engine::CpuReference, &frames, &[(0, 2)], &grid())
        .unwrap_err();
    assert!(
        matches!(err, KernelError::InvalidInput { .. }) && err.to_string().contains("outside"),
        "{err}"
    );
    assert!(lk.run(Engine::CpuReference, &frames, &[], &grid()).is_err());
    let wide = LucasKanade {
        radius: 9,
        ..LucasKanade::default()
    };
    assert!(wide
        .run(Engine::CpuReference, &frames, &[(0, 1)], &grid())
        .is_err());
}

/// The largest configuration the tracker accepts — every pyramid level, the widest window, the most
/// Gauss–Newton iterations, none ended early (epsilon 0) — gives the CPU reference's tracks on wgpu too.
/// lavapipe ends all of a shader invocation's loops once they have run 65,535 iterations together, silently
/// (README, "Trainer kernels"): with 42 iterations here its tracks were 15 px off, with 40 0.05 px, and the
/// two engines' f32 arithmetic alone differs by under 0.01 px at 1 to 36 iterations.
#[test]
fn the_largest_configuration_tracks_alike_on_both_engines() {
    use deltavla_kernels::tracking::{MAX_ITERATIONS, MAX_LEVELS, MAX_RADIUS};
    let lk = LucasKanade {
        levels: MAX_LEVELS,
        radius: MAX_RADIUS,
        iterations: MAX_ITERATIONS,
        epsilon: 0.0,
        ..LucasKanade::default()
    };
    let (cpu, gpu) = on_both_engines(&lk);
    for (i, (c, g)) in cpu.displacement.iter().zip(&gpu.displacement).enumerate() {
        let off = (c[0] - g[0]).abs().max((c[1] - g[1]).abs());
        assert!(off <= 0.02, "track {i}: cpu {c:?} gpu {g:?}");
    }
    let too_many = LucasKanade {
        iterations: MAX_ITERATIONS + 1,
        ..lk
    };
    let err = too_many
        .run(
            Engine::CpuReference,
            &shifted_pair([0.0, 0.0]),
            &[(0, 1)],
            &grid(),
        )
        .unwrap_err();
    assert!(err.to_string().contains("iterations"), "{err}");
}
