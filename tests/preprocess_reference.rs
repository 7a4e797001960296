//! The preprocessing resizes against the real libraries on random sizes and images: Depth-Anything's
//! `cv2.resize(INTER_CUBIC)` (OpenCV from `.ci/run`'s Python), SAM's Pillow `BILINEAR`, OpenVLA's processor
//! (Pillow `BICUBIC` to the model's square, torchvision's `ToTensor` + `Normalize` written in numpy float32,
//! six channels), and CoTracker's
//! `align_corners=True` bilinear written in numpy from its definition (`tests/python/resize_reference.py`).
//! None of that code shares anything with the coefficient tables of our launchers and CPU references, so a
//! wrong coefficient, tap window or size rule fails here on both engines.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::path::Path;
use std::process::Command;
use std::sync::OnceLock;

use deltavla_kernels::preprocess::{
    CotrackerPreprocess, DepthAnythingPreprocess, OpenvlaPreprocess, SamPreprocess, ValueRange,
};
use deltavla_kernels::testing::{assert_close, shared_gpu, Tolerance};
use deltavla_kernels::{Engine, FrameBatch};
use serde_json::{json, Value};

/// A small deterministic generator (xorshift64*), so a failure names a reproducible case.
struct Random(u64);

impl Random {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in `low..=high`.
    fn between(&mut self, low: usize, high: usize) -> usize {
        low + (self.next() % (high - low + 1) as u64) as usize
    }

    fn image(&mut self, len: usize) -> Vec<u8> {
        (0..len).map(|_| (self.next() >> 56) as u8).collect()
    }
}

struct Case {
    name: String,
    kind: &'static str,
    frames: usize,
    h: usize,
    w: usize,
    pixels: Vec<u8>,
    /// depth/sam: the target length; cotracker: the model resolution.
    target: usize,
    out: (usize, usize),
}

/// Random cases of every kind: up- and downscaling, odd sizes, thin images.
fn cases() -> Vec<Case> {
    let mut random = Random(0x5eed_1234_abcd_0042);
    let mut cases = Vec::new();
    for (kind, count) in [("depth", 10), ("sam", 10), ("openvla", 8), ("cotracker", 6)] {
        for i in 0..count {
            let (h, w) = if i == 0 {
                (random.between(1, 3), random.between(20, 90)) // a thin strip
            } else if kind == "openvla" && i == 1 {
                (256, 256)
            } else {
                (random.between(5, 160), random.between(5, 160))
            };
            let frames = if kind == "cotracker" {
                random.between(1, 3)
            } else {
                1
            };
            let (target, out) = match kind {
                "depth" => (14 * random.between(1, 12), (0, 0)),
                // A strip's short side must keep at least one pixel (int(side · t / long + 0.5) ≥ 1).
                "sam" if i == 0 => (random.between(2 * w, 4 * w), (0, 0)),
                "sam" => (random.between(8, 200), (0, 0)),
                // LIBERO's 256² and 128² frames to openvla-7b's 224 first, then random sizes both ways.
                "openvla" if i == 1 => (224, (0, 0)),
                "openvla" => (random.between(4, 240), (0, 0)),
                _ => (0, (random.between(2, 120), random.between(2, 120))),
            };
            cases.push(Case {
                name: format!("{kind}{i}"),
                kind,
                frames,
                h,
                w,
                pixels: random.image(frames * h * w * 3),
                target,
                out,
            });
        }
    }
    cases
}

/// Output bytes, size, and OpenVLA's `pixel_values` (openvla cases).
type Output = (Vec<u8>, (usize, usize), Option<Vec<f32>>);

/// The random cases and what the real libraries made of each: output bytes and size.
struct Reference {
    cases: Vec<Case>,
    outputs: Vec<Output>,
}

/// The Python reference, run once for both engines' tests; `None` when Python or a module is missing
/// outside CI (`python_with` fails the test under CI=true).
fn reference() -> Option<&'static Reference> {
    static REFERENCE: OnceLock<Option<Reference>> = OnceLock::new();
    REFERENCE
        .get_or_init(|| {
            let python = common::python_with(&["cv2", "PIL", "numpy"])?;
            Some(run_reference(python, cases()))
        })
        .as_ref()
}

/// Runs `tests/python/resize_reference.py` over every case and reads back its outputs and sizes.
fn run_reference(python: &str, cases: Vec<Case>) -> Reference {
    let dir = common::fresh_dir("resize-reference");
    let listed: Vec<Value> = cases
        .iter()
        .map(|c| {
            std::fs::write(dir.join(format!("{}.u8", c.name)), &c.pixels).unwrap();
            json!({"name": c.name, "kind": c.kind, "frames": c.frames, "h": c.h, "w": c.w,
                   "target": c.target, "out_h": c.out.0, "out_w": c.out.1})
        })
        .collect();
    std::fs::write(dir.join("cases.json"), Value::Array(listed).to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/resize_reference.py");
    let output = Command::new(python)
        .arg(&script)
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "resize_reference.py failed:\n{}",
        common::text(&output.stderr)
    );
    let sizes: Value =
        serde_json::from_slice(&std::fs::read(dir.join("sizes.json")).unwrap()).unwrap();
    let outputs = cases
        .iter()
        .map(|case| {
            let bytes = std::fs::read(dir.join(format!("{}.out", case.name))).unwrap();
            let planes = (case.kind == "openvla")
                .then(|| f32s(&std::fs::read(dir.join(format!("{}.f32", case.name))).unwrap()));
            let size = &sizes[&case.name];
            let size = (
                size[0].as_u64().unwrap() as usize,
                size[1].as_u64().unwrap() as usize,
            );
            (bytes, size, planes)
        })
        .collect();
    let _ = std::fs::remove_dir_all(&dir);
    Reference { cases, outputs }
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// Exact equality of two uint8 HWC pictures, reporting how many values differ and the first few.
fn assert_same_pixels(what: &str, ours: &[u8], theirs: &[u8], width: usize) {
    assert_eq!(ours.len(), theirs.len(), "{what}: length");
    let differing: Vec<String> = (0..ours.len())
        .filter(|&i| ours[i] != theirs[i])
        .map(|i| {
            let (pixel, channel) = (i / 3, i % 3);
            format!(
                "(y {}, x {}, c {channel}): ours {} Pillow {}",
                pixel / width,
                pixel % width,
                ours[i],
                theirs[i]
            )
        })
        .collect();
    assert!(
        differing.is_empty(),
        "{what}: {} of {} values differ from Pillow's, first: {:?}",
        differing.len(),
        ours.len(),
        &differing[..differing.len().min(6)]
    );
}

/// Depth-Anything's normalised tensor: OpenCV computes in f64 with f32 coefficients, as our code does, so the
/// two agree to float32 rounding of values up to ~2.7 in magnitude.
const DEPTH_TOLERANCE: Tolerance = Tolerance {
    max_abs: 2e-6,
    max_rel: 1e-6,
};
/// CoTracker's resize on 0..255 values: our source coordinates are f32, as PyTorch computes them, against
/// numpy's f64: |Δx| ≤ 160 px · 2⁻²³ ≈ 2e-5 px at these sizes, times a slope of at most 255 per pixel.
const COTRACKER_TOLERANCE: Tolerance = Tolerance {
    max_abs: 5e-3,
    max_rel: 1e-6,
};

/// OpenVLA's `pixel_values` from identical bytes: the same f32 formula, `(v / 255 − mean) / std`; a GPU's
/// division may round differently by an ulp or two (values are at most 2.7 in magnitude).
const OPENVLA_TOLERANCE: Tolerance = Tolerance {
    max_abs: 1e-6,
    max_rel: 0.0,
};

fn check(engine: Engine<'_>) {
    let Some(reference) = reference() else {
        return;
    };
    for (case, (expected_bytes, theirs, planes)) in reference.cases.iter().zip(&reference.outputs) {
        let (expected_bytes, theirs) = (expected_bytes.as_slice(), *theirs);
        let what = format!(
            "{} ({}×{}, {} frame(s), target {}) on {}",
            case.name,
            case.h,
            case.w,
            case.frames,
            case.target,
            engine.name()
        );
        let batch = FrameBatch::new(&case.name, case.frames, case.h, case.w, &case.pixels).unwrap();
        match case.kind {
            "depth" => {
                let out = DepthAnythingPreprocess::with_input_size(case.target)
                    .run(engine, &batch)
                    .unwrap();
                assert_eq!((out.height, out.width), theirs, "{what}: size");
                assert_close(&what, &out.data, &f32s(expected_bytes), DEPTH_TOLERANCE);
            }
            "sam" => {
                let out = SamPreprocess::with_target_length(case.target)
                    .run(engine, &batch)
                    .unwrap();
                assert_eq!(
                    (out.resized_height, out.resized_width),
                    theirs,
                    "{what}: size"
                );
                assert_same_pixels(&what, &out.resized, expected_bytes, out.resized_width);
            }
            "openvla" => {
                let out = OpenvlaPreprocess::new(case.target)
                    .run(engine, &batch)
                    .unwrap();
                assert_eq!((case.target, case.target), theirs, "{what}: size");
                assert_same_pixels(&what, &out.resized, expected_bytes, case.target);
                let planes = planes.as_ref().unwrap();
                assert_close(&what, &out.tensor.data, planes, OPENVLA_TOLERANCE);
            }
            _ => {
                let cotracker = CotrackerPreprocess {
                    height: case.out.0,
                    width: case.out.1,
                    range: ValueRange::Raw255,
                };
                let out = cotracker.run(engine, &batch).unwrap();
                assert_eq!((out.height, out.width), theirs, "{what}: size");
                assert_close(&what, &out.data, &f32s(expected_bytes), COTRACKER_TOLERANCE);
            }
        }
    }
}

#[test]
fn preprocessing_matches_opencv_pillow_and_numpy_on_random_sizes_cpu_reference() {
    check(Engine::CpuReference);
}

#[test]
fn preprocessing_matches_opencv_pillow_and_numpy_on_random_sizes_wgpu() {
    check(Engine::Wgpu(shared_gpu()));
}
