//! The WGSL kernels and their CPU references agree on batched inputs larger than the fixtures, at the
//! resolutions the pipeline uses, within the tolerance stated per kernel below.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use deltavla_kernels::preprocess::{
    CotrackerPreprocess, DepthAnythingPreprocess, SamPreprocess, ValueRange,
};
use deltavla_kernels::testing::{assert_close, shared_gpu, synthetic_frames, Tolerance};
use deltavla_kernels::{Engine, FrameBatch, KernelError};

/// GPU: f32 accumulation of 16 taps; CPU: OpenCV-style f64 passes. Outputs lie in about [−2.2, 2.7].
const DEPTH_TOLERANCE: Tolerance = Tolerance {
    max_abs: 1e-5,
    max_rel: 1e-5,
};
/// Same f32 arithmetic in the same order on both sides; only fused multiply-adds may differ. 0..255 scale.
const COTRACKER_TOLERANCE: Tolerance = Tolerance {
    max_abs: 1e-3,
    max_rel: 1e-6,
};
/// The u8 resize is integer arithmetic (exact); the normalisation is one f32 subtract and divide, where WGSL
/// allows 2.5 ulp for the division.
const SAM_TENSOR_TOLERANCE: Tolerance = Tolerance {
    max_abs: 2e-6,
    max_rel: 1e-6,
};

const FRAMES: usize = 3;

#[test]
fn engines_agree_depth_anything_preprocess_libero_frames() {
    let pixels = synthetic_frames(FRAMES, 128, 128, 7);
    let batch = FrameBatch::new("test", FRAMES, 128, 128, &pixels).unwrap();
    let config = DepthAnythingPreprocess::with_input_size(196);
    let cpu = config.run(Engine::CpuReference, &batch).unwrap();
    let gpu = config.run(Engine::Wgpu(shared_gpu()), &batch).unwrap();
    assert_eq!((gpu.frames, gpu.height, gpu.width), (FRAMES, 196, 196));
    assert_close(
        "depth preprocess gpu vs cpu",
        &gpu.data,
        &cpu.data,
        DEPTH_TOLERANCE,
    );
}

#[test]
fn engines_agree_depth_anything_preprocess_non_square_downscale() {
    let pixels = synthetic_frames(2, 120, 200, 8);
    let batch = FrameBatch::new("test", 2, 120, 200, &pixels).unwrap();
    let config = DepthAnythingPreprocess::with_input_size(70);
    let cpu = config.run(Engine::CpuReference, &batch).unwrap();
    let gpu = config.run(Engine::Wgpu(shared_gpu()), &batch).unwrap();
    assert_eq!((gpu.height, gpu.width), (70, 112));
    assert_close(
        "depth preprocess gpu vs cpu",
        &gpu.data,
        &cpu.data,
        DEPTH_TOLERANCE,
    );
}

#[test]
fn engines_agree_sam_preprocess_upscale_and_downscale() {
    for (h, w, target) in [(128, 128, 256), (96, 150, 64)] {
        let pixels = synthetic_frames(FRAMES, h, w, 9);
        let batch = FrameBatch::new("test", FRAMES, h, w, &pixels).unwrap();
        let sam = SamPreprocess::with_target_length(target);
        let cpu = sam.run(Engine::CpuReference, &batch).unwrap();
        let gpu = sam.run(Engine::Wgpu(shared_gpu()), &batch).unwrap();
        assert_eq!(
            gpu.resized, cpu.resized,
            "{h}x{w}->{target}: Pillow's u8 resize must be bit-exact"
        );
        assert_close(
            "sam tensor gpu vs cpu",
            &gpu.tensor.data,
            &cpu.tensor.data,
            SAM_TENSOR_TOLERANCE,
        );
    }
}

#[test]
fn engines_agree_cotracker_preprocess_clip() {
    let pixels = synthetic_frames(4, 128, 128, 10);
    let batch = FrameBatch::new("test", 4, 128, 128, &pixels).unwrap();
    for range in [ValueRange::Raw255, ValueRange::SignedUnit] {
        let cotracker = CotrackerPreprocess {
            height: 224,
            width: 224,
            range,
        };
        let cpu = cotracker.run(Engine::CpuReference, &batch).unwrap();
        let gpu = cotracker.run(Engine::Wgpu(shared_gpu()), &batch).unwrap();
        assert_close(
            "cotracker gpu vs cpu",
            &gpu.data,
            &cpu.data,
            COTRACKER_TOLERANCE,
        );
    }
}

/// Frames are independent: a frame's output does not depend on its neighbours in the batch.
#[test]
fn batching_does_not_change_a_frames_output() {
    let pixels = synthetic_frames(FRAMES, 64, 80, 11);
    let all = FrameBatch::new("test", FRAMES, 64, 80, &pixels).unwrap();
    let config = DepthAnythingPreprocess::with_input_size(56);
    let gpu = Engine::Wgpu(shared_gpu());
    let together = config.run(gpu, &all).unwrap();
    for frame in 0..FRAMES {
        let alone = config.run(gpu, &all.slice(frame, frame + 1)).unwrap();
        assert_eq!(alone.frame(0), together.frame(frame), "frame {frame}");
    }
}

#[test]
fn empty_batches_and_zero_sized_images_are_clear_errors_on_every_engine() {
    for engine in [Engine::CpuReference, Engine::Wgpu(shared_gpu())] {
        let empty = FrameBatch {
            frames: 0,
            height: 4,
            width: 4,
            pixels: &[],
        };
        let zero_width = FrameBatch {
            frames: 1,
            height: 4,
            width: 0,
            pixels: &[],
        };
        for batch in [empty, zero_width] {
            let errors = [
                DepthAnythingPreprocess::default().run(engine, &batch).err(),
                SamPreprocess::default().run(engine, &batch).err(),
                CotrackerPreprocess::default()
                    .run(engine, &batch)
                    .map(|_| ())
                    .err(),
            ];
            for err in errors {
                let err = err.expect("an invalid batch must be rejected");
                assert!(matches!(err, KernelError::InvalidInput { .. }), "{err}");
                let text = err.to_string();
                assert!(
                    text.contains("empty batch") || text.contains("zero-sized"),
                    "{text}"
                );
            }
        }
    }
    let short = FrameBatch::new("k", 2, 4, 4, &[0u8; 10])
        .unwrap_err()
        .to_string();
    assert!(
        short.contains("10 bytes") && short.contains("need 96"),
        "{short}"
    );
}
