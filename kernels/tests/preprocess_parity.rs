//! Parity of the preprocessing kernels with the reference Python preprocessing, on both engines, driven by
//! `manifest.json` of the golden fixtures (`$FIXTURES_DIR`, default `../shared/fixtures`): cases, sizes,
//! constants and tolerances all come from the manifest.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use deltavla_kernels::preprocess::{
    CotrackerPreprocess, DepthAnythingPreprocess, SamPreprocess, ValueRange,
};
use deltavla_kernels::testing::fixtures::{as_usize, Consumer, Fixture, Manifest};
use deltavla_kernels::testing::{assert_close, host_values, Tolerance};
use deltavla_kernels::{burn_device_tests, engine_tests};
use deltavla_kernels::{Engine, FrameBatch};
use serde_json::Value;

const DEPTH: Consumer = Consumer {
    fixture: "depth_anything_v2_preprocess",
    files: &["io"],
    tensors: &["*_image_rgb_u8", "*_tensor"],
};

const SAM: Consumer = Consumer {
    fixture: "sam_preprocess",
    files: &["io"],
    tensors: &["*_image_rgb_u8", "*_resized_u8", "*_tensor"],
};

/// What the SAM op's test reads: the op returns the model input only, not the resized picture.
const SAM_OP: Consumer = Consumer {
    fixture: "sam_preprocess",
    files: &["io"],
    tensors: &["*_image_rgb_u8", "*_tensor"],
};

/// What the CoTracker op's test reads (the query scaling is not part of the op).
const COTRACKER_OP: Consumer = Consumer {
    fixture: "cotracker_resize",
    files: &["io"],
    tensors: &["video_u8", "resized"],
};

const COTRACKER: Consumer = Consumer {
    fixture: "cotracker_resize",
    files: &["io"],
    tensors: &["video_u8", "resized", "queries", "queries_scaled"],
};

/// The fixture's cases (`config.cases`), each with its name; a fixture without any fails.
fn case_names(fixture: &Fixture) -> Vec<(String, Value)> {
    let cases: Vec<(String, Value)> = fixture.config()["cases"]
        .as_array()
        .unwrap_or_else(|| panic!("{}: config.cases missing", fixture.name))
        .iter()
        .map(|case| {
            (
                case["name"].as_str().expect("case name").to_string(),
                case.clone(),
            )
        })
        .collect();
    assert!(!cases.is_empty(), "{}: config.cases is empty", fixture.name);
    cases
}

/// Reads `key=[a, b, c]` or `key=n` out of the manifest's textual transform description.
fn transform_numbers(transform: &str, key: &str) -> Vec<f64> {
    let start = transform
        .find(&format!("{key}="))
        .unwrap_or_else(|| panic!("transform description has no '{key}='"))
        + key.len()
        + 1;
    let rest = &transform[start..];
    let text = if let Some(list) = rest.strip_prefix('[') {
        &list[..list.find(']').expect("closing bracket")]
    } else {
        &rest[..rest.find([',', ')']).unwrap_or(rest.len())]
    };
    text.split(',')
        .map(|n| n.trim().parse().expect("a number"))
        .collect()
}

fn depth_config(fixture: &Fixture, input_size: usize) -> DepthAnythingPreprocess {
    let transform = fixture.config()["transform"]
        .as_str()
        .expect("config.transform");
    let mean = transform_numbers(transform, "mean");
    let std = transform_numbers(transform, "std");
    DepthAnythingPreprocess {
        input_size,
        multiple_of: transform_numbers(transform, "ensure_multiple_of")[0] as usize,
        mean: [mean[0], mean[1], mean[2]],
        std: [std[0], std[1], std[2]],
    }
}

/// Every case of the Depth-Anything preprocessing fixture on `engine`.
fn check_depth(engine: Engine<'_>) {
    let fixture = Manifest::load().fixture(&DEPTH);
    let io = fixture.tensors("io");
    for (name, case) in case_names(&fixture) {
        let (h, w) = (as_usize(&case["h"], "h"), as_usize(&case["w"], "w"));
        let config = depth_config(&fixture, as_usize(&case["input_size"], "input_size"));
        let image = io.u8(&format!("{name}_image_rgb_u8"));
        assert_eq!(image.shape, vec![h, w, 3]);
        let tensor_name = format!("{name}_tensor");
        let expected = io.f32(&tensor_name);
        assert_eq!(expected.shape, fixture.shape(&tensor_name));

        let batch = FrameBatch::new("test", 1, h, w, &image.data).unwrap();
        let out = config.run(engine, &batch).unwrap();
        assert_eq!(
            vec![out.frames, out.channels, out.height, out.width],
            expected.shape
        );
        assert_close(
            &format!("{tensor_name} on {}", engine.name()),
            &out.data,
            &expected.data,
            fixture.tolerance(&tensor_name),
        );
    }
}

/// The Depth-Anything preprocessing as the Burn op (`to_tensor`, the model's input computed on the model's
/// device) on `device`, every fixture case, with the fixture's tolerances.
fn check_depth_on_burn(device: &burn::tensor::Device) {
    let fixture = Manifest::load().fixture(&DEPTH);
    let io = fixture.tensors("io");
    for (name, case) in case_names(&fixture) {
        let (h, w) = (as_usize(&case["h"], "h"), as_usize(&case["w"], "w"));
        let config = depth_config(&fixture, as_usize(&case["input_size"], "input_size"));
        let image = io.u8(&format!("{name}_image_rgb_u8"));
        let tensor_name = format!("{name}_tensor");
        let expected = io.f32(&tensor_name);
        let batch = FrameBatch::new("test", 1, h, w, &image.data).unwrap();
        let out = config.to_tensor(&batch, device).unwrap();
        assert_eq!(out.dims().to_vec(), expected.shape, "{tensor_name}");
        assert_close(
            &format!("{tensor_name} as a Burn op on {device:?}"),
            &host_values(out),
            &expected.data,
            fixture.tolerance(&tensor_name),
        );
    }
}

/// The SAM preprocessing the fixture describes (`config.target_length`, `pixel_mean`, `pixel_std`).
fn sam_config(fixture: &Fixture) -> SamPreprocess {
    let config = fixture.config();
    let triple = |key: &str| -> [f32; 3] {
        let values: Vec<f32> = config[key]
            .as_array()
            .unwrap_or_else(|| panic!("config.{key}"))
            .iter()
            .map(|v| v.as_f64().expect("number") as f32)
            .collect();
        [values[0], values[1], values[2]]
    };
    SamPreprocess {
        target_length: fixture.config_usize("target_length"),
        pixel_mean: triple("pixel_mean"),
        pixel_std: triple("pixel_std"),
    }
}

/// Every case of the SAM preprocessing fixture on `engine`: the resized uint8 picture and the tensor.
fn check_sam(engine: Engine<'_>) {
    let fixture = Manifest::load().fixture(&SAM);
    let io = fixture.tensors("io");
    let sam = sam_config(&fixture);
    for (name, case) in case_names(&fixture) {
        let (h, w) = (as_usize(&case["h"], "h"), as_usize(&case["w"], "w"));
        let image = io.u8(&format!("{name}_image_rgb_u8"));
        let batch = FrameBatch::new("test", 1, h, w, &image.data).unwrap();
        let out = sam.run(engine, &batch).unwrap();

        let resized_name = format!("{name}_resized_u8");
        let resized = io.u8(&resized_name);
        assert_eq!(
            vec![out.resized_height, out.resized_width, 3],
            fixture.shape(&resized_name)
        );
        assert_close(
            &format!("{resized_name} on {}", engine.name()),
            &out.resized,
            &resized.data,
            fixture.tolerance(&resized_name),
        );
        let tensor_name = format!("{name}_tensor");
        let tensor = io.f32(&tensor_name);
        assert_eq!(
            vec![1, out.tensor.channels, out.tensor.height, out.tensor.width],
            fixture.shape(&tensor_name)
        );
        assert_close(
            &format!("{tensor_name} on {}", engine.name()),
            &out.tensor.data,
            &tensor.data,
            fixture.tolerance(&tensor_name),
        );
    }
}

/// The SAM preprocessing as the Burn op (`to_tensor`: Pillow's resize, normalisation and padding on the
/// model's device) on `device`, every fixture case, against Pillow's tensor with the fixture's tolerance. A
/// resize one byte off moves a value by 1/std, far outside it.
fn check_sam_on_burn(device: &burn::tensor::Device) {
    let fixture = Manifest::load().fixture(&SAM_OP);
    let io = fixture.tensors("io");
    let sam = sam_config(&fixture);
    for (name, case) in case_names(&fixture) {
        let (h, w) = (as_usize(&case["h"], "h"), as_usize(&case["w"], "w"));
        let image = io.u8(&format!("{name}_image_rgb_u8"));
        let batch = FrameBatch::new("test", 1, h, w, &image.data).unwrap();
        let tensor_name = format!("{name}_tensor");
        let expected = io.f32(&tensor_name);
        let out = sam.to_tensor(&batch, device).unwrap();
        assert_eq!(
            out.dims().to_vec(),
            fixture.shape(&tensor_name),
            "{tensor_name}"
        );
        assert_close(
            &format!("{tensor_name} as a Burn op on {device:?}"),
            &host_values(out),
            &expected.data,
            fixture.tolerance(&tensor_name),
        );
    }
}

/// The SAM op on batches of several frames, at sizes the fixture may not have (up- and downscaling, the
/// vertical pass first and second), against the CPU reference: the same bytes, since both resize in
/// Pillow's integer arithmetic and normalise with one f32 subtraction and division.
fn check_sam_batches_on_burn(device: &burn::tensor::Device) {
    for (h, w, target) in [(20, 28, 64), (90, 30, 32), (33, 70, 48), (48, 48, 48)] {
        let sam = SamPreprocess::with_target_length(target);
        let pixels = deltavla_kernels::testing::synthetic_frames(3, h, w, (h * w) as u64);
        let batch = FrameBatch::new("test", 3, h, w, &pixels).unwrap();
        let expected = sam.run(Engine::CpuReference, &batch).unwrap().tensor;
        let got = host_values(sam.to_tensor(&batch, device).unwrap());
        assert_eq!(got.len(), expected.data.len());
        let differing = got
            .iter()
            .zip(&expected.data)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(
            differing, 0,
            "{h}×{w} → {target} on {device:?}: {differing} values differ"
        );
    }
}

/// The fixture's video is [B, T, 3, H, W]; kernels take HWC frames.
fn chw_to_hwc(chw: &[u8], frames: usize, h: usize, w: usize) -> Vec<u8> {
    let mut hwc = vec![0u8; chw.len()];
    for f in 0..frames {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    hwc[((f * h + y) * w + x) * 3 + c] = chw[((f * 3 + c) * h + y) * w + x];
                }
            }
        }
    }
    hwc
}

/// The fixture's video as HWC frames and the resize it describes (`config.hw`, `model_resolution`, `T`).
fn cotracker_case(
    fixture: &Fixture,
    range: ValueRange,
) -> (Vec<u8>, [usize; 3], CotrackerPreprocess) {
    let config = fixture.config();
    let pair = |key: &str| {
        (
            as_usize(&config[key][0], key),
            as_usize(&config[key][1], key),
        )
    };
    let (h, w) = pair("hw");
    let (model_h, model_w) = pair("model_resolution");
    let frames = fixture.config_usize("T");
    let video = fixture.tensors("io").u8("video_u8");
    let pixels = chw_to_hwc(&video.data, frames, h, w);
    let cotracker = CotrackerPreprocess {
        height: model_h,
        width: model_w,
        range,
    };
    (pixels, [frames, h, w], cotracker)
}

fn check_cotracker(engine: Engine<'_>, range: ValueRange) {
    let fixture = Manifest::load().fixture(&COTRACKER);
    let io = fixture.tensors("io");
    let (pixels, [frames, h, w], cotracker) = cotracker_case(&fixture, range);
    let batch = FrameBatch::new("test", frames, h, w, &pixels).unwrap();
    let out = cotracker.run(engine, &batch).unwrap();
    let expected = io.f32("resized");
    assert_eq!(
        vec![1, out.frames, out.channels, out.height, out.width],
        fixture.shape("resized")
    );
    let tolerance = fixture.tolerance("resized");
    match range {
        ValueRange::Raw255 => assert_close(
            &format!("resized on {}", engine.name()),
            &out.data,
            &expected.data,
            tolerance,
        ),
        ValueRange::SignedUnit => {
            // The reference stores 0..255; the network sees 2·v/255 − 1, so the tolerance scales by 2/255.
            let mapped: Vec<f32> = expected
                .data
                .iter()
                .map(|v| 2.0 * (v / 255.0) - 1.0)
                .collect();
            let scaled = Tolerance {
                max_abs: tolerance.max_abs * 2.0 / 255.0 + 1e-6,
                max_rel: tolerance.max_rel,
            };
            assert_close(
                &format!("resized [-1,1] on {}", engine.name()),
                &out.data,
                &mapped,
                scaled,
            );
        }
    }

    let queries = io.f32("queries");
    let mut points: Vec<[f32; 3]> = queries
        .data
        .chunks_exact(3)
        .map(|q| [q[0], q[1], q[2]])
        .collect();
    cotracker.scale_queries(&mut points, h, w).unwrap();
    let flat: Vec<f32> = points.concat();
    assert_close(
        "queries_scaled",
        &flat,
        &io.f32("queries_scaled").data,
        fixture.tolerance("queries_scaled"),
    );
}

/// The CoTracker resize as the Burn op (`to_tensor`, on the tracker's device) on `device`, against the
/// reference's 0..255 values with the fixture's tolerance.
fn check_cotracker_on_burn(device: &burn::tensor::Device) {
    let fixture = Manifest::load().fixture(&COTRACKER_OP);
    let (pixels, [frames, h, w], cotracker) = cotracker_case(&fixture, ValueRange::Raw255);
    let batch = FrameBatch::new("test", frames, h, w, &pixels).unwrap();
    let out = cotracker.to_tensor(&batch, device).unwrap();
    let expected = fixture.tensors("io").f32("resized");
    let mut shape = vec![1];
    shape.extend(out.dims());
    assert_eq!(shape, fixture.shape("resized"));
    assert_close(
        &format!("resized as a Burn op on {device:?}"),
        &host_values(out),
        &expected.data,
        fixture.tolerance("resized"),
    );
}

engine_tests! {
    fn depth_anything_preprocess_parity(engine) { check_depth(engine) }
    fn sam_preprocess_parity(engine) { check_sam(engine) }
    fn cotracker_preprocess_parity_raw(engine) { check_cotracker(engine, ValueRange::Raw255) }
    fn cotracker_preprocess_parity_signed(engine) { check_cotracker(engine, ValueRange::SignedUnit) }
}

burn_device_tests! {
    fn depth_anything_preprocess_op_parity(device) { check_depth_on_burn(&device) }
    fn sam_preprocess_op_parity(device) { check_sam_on_burn(&device) }
    fn sam_preprocess_op_matches_the_reference_on_batches(device) { check_sam_batches_on_burn(&device) }
    fn cotracker_preprocess_op_parity(device) { check_cotracker_on_burn(&device) }
}
