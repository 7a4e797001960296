//! CoTracker3 online against the reference PyTorch run (`cotracker3_online_tiny` in `../shared/fixtures`, or
//! `$FIXTURES_DIR`), sliding windows over the whole clip (`sliding_*`, the reference's
//! `forward(…, is_online=False)`), on Burn's CPU backend and on the wgpu device: the first window's
//! intermediates and the tracks, visibility and confidence of the clip, within the manifest's tolerance.
//! And the streaming case (`stream_*`): chunk by chunk through one session, the outputs of the last call.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod cotracker_common;

use burn::prelude::*;
use cotracker_common::{assert_grid_points, config, queries_tensor, trace_tensor, video_tensor};
use deltavla_kernels::testing::assert_close;
use deltavla_kernels::testing::fixtures::{as_usize, Consumer, Fixture, Manifest};
use deltavla_models::{Checkpoint, Cotracker3};

const PREFIX: &str = "sliding_";

/// The sliding-window run (and the support grid of its queries); the streaming run.
const SLIDING: Consumer = Consumer {
    fixture: "cotracker3_online_tiny",
    files: &["weights", "io"],
    tensors: &["video_u8", "queries", "grid_points", "sliding_*"],
};
const STREAM: Consumer = Consumer {
    fixture: "cotracker3_online_tiny",
    files: &["weights", "io"],
    tensors: &["video_u8", "queries", "stream_*"],
};

/// What a run needs: the fixture, its model resolution, the model from its weights, and its video and
/// queries as tensors on `device`.
struct Setup {
    fixture: Fixture,
    resolution: [usize; 2],
    model: Cotracker3,
    video: Tensor<5>,
    queries: Tensor<3>,
}

fn setup(consumer: &Consumer, device: &Device) -> Setup {
    let fixture = Manifest::load().fixture(consumer);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).unwrap();
    let cfg = config(&fixture, &checkpoint);
    let model = Cotracker3::from_checkpoint(&checkpoint, &cfg, device).unwrap();
    let io = fixture.tensors("io");
    let video = video_tensor(&io, "video_u8", device);
    let queries = queries_tensor(&io, "queries", device);
    Setup {
        resolution: cfg.model_resolution,
        fixture,
        model,
        video,
        queries,
    }
}

fn check_sliding(device: &Device) {
    let Setup {
        fixture,
        resolution,
        model,
        video,
        queries,
    } = setup(&SLIDING, device);
    let io = fixture.tensors("io");
    // The support grid: `n²` points over the model resolution, `n` read from the tensor's shape.
    let points = fixture.shape("grid_points")[1];
    let size = (1..=points)
        .find(|n| n * n == points)
        .expect("a square grid");
    assert_grid_points(&fixture, &io, size, resolution);
    let sliding = fixture.config_section("sliding");
    assert_eq!(video.dims()[1], as_usize(&sliding["T"], "T"));
    let trace = model.trace_windows(video, queries, as_usize(&sliding["iters"], "iters"));
    let names: Vec<String> = (fixture.tensor_names().iter())
        .filter(|k| k.starts_with(PREFIX))
        .cloned()
        .collect();
    assert!(!names.is_empty(), "the manifest lists no {PREFIX}* tensor");
    for name in &names {
        let expected = io.f32(name);
        let (shape, ours) = trace_tensor(&trace, &name[PREFIX.len()..]);
        assert_eq!(shape, expected.shape, "{name}: shape");
        assert_close(name, &ours, &expected.data, fixture.tolerance(name));
    }
}

deltavla_kernels::burn_device_tests! {
    fn cotracker_online_parity_sliding(device) {
        check_sliding(&device)
    }
}

/// The streaming schedule of the manifest (`stream.chunks`), one session; the outputs of the last call.
fn check_stream(device: &Device) {
    let Setup {
        fixture,
        model,
        video,
        queries,
        ..
    } = setup(&STREAM, device);
    let io = fixture.tensors("io");
    let stream = fixture.config_section("stream");
    let iters = as_usize(&stream["iters"], "iters");
    let mut session = model.online();
    let mut last = None;
    for chunk in stream["chunks"].as_array().unwrap() {
        let (a, b) = (as_usize(&chunk[0], "chunk"), as_usize(&chunk[1], "chunk"));
        last = Some(session.step(video.clone().slice_dim(1, a..b), queries.clone(), iters));
    }
    let (coords, vis, conf) = last.unwrap();
    for (name, shape, values) in [
        ("stream_coords", coords.dims().to_vec(), coords.into_data()),
        ("stream_vis", vis.dims().to_vec(), vis.into_data()),
        ("stream_conf", conf.dims().to_vec(), conf.into_data()),
    ] {
        let expected = io.f32(name);
        assert_eq!(shape, expected.shape, "{name}: shape");
        let ours = values.try_into_vec::<f32>().unwrap();
        assert_close(name, &ours, &expected.data, fixture.tolerance(name));
    }
}

deltavla_kernels::burn_device_tests! {
    fn cotracker_online_parity_stream(device) {
        check_stream(&device)
    }
}
