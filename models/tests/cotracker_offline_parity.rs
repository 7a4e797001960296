//! CoTracker3 offline against the reference PyTorch run (`cotracker3_offline_tiny` in `../shared/fixtures`,
//! or `$FIXTURES_DIR`), on Burn's CPU backend and on the wgpu device: the encoder's raw features of frame 0,
//! the interpolated time embedding, the correlation MLP's input and output and the update transformer's input
//! and output of refinement iteration 0, and the final tracks, visibility and confidence, each within the
//! manifest's tolerance. Sizes come from the manifest's config (and the encoder's widths from the weights).
//! The predictor case (`predictor_*`, `grid_points`) runs the offline predictor end to end.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use burn::prelude::*;
use deltavla_kernels::testing::assert_close;
use deltavla_kernels::testing::fixtures::{
    as_usize, checkpoint_listing, Consumer, Fixture, Manifest,
};
use deltavla_models::{Checkpoint, Cotracker3, Cotracker3Config};

mod cotracker_common;

use cotracker_common::{assert_grid_points, config, queries_tensor, trace_tensor, video_tensor};

/// The model run (the inputs, then the intermediates and outputs it compares); the predictor run
/// (`check_predictor`); the checks on the weights alone.
const MODEL: Consumer = Consumer {
    fixture: "cotracker3_offline_tiny",
    files: &["weights", "io"],
    tensors: &[
        "video_u8",
        "queries",
        "fnet_frame0",
        "time_emb_used",
        "corr_mlp_in_iter0",
        "corr_mlp_out_iter0",
        "updateformer_in_iter0",
        "updateformer_out_iter0",
        "coords",
        "vis",
        "conf",
    ],
};
const PREDICTOR: Consumer = Consumer {
    fixture: "cotracker3_offline_tiny",
    files: &["weights", "io"],
    tensors: &["grid_points", "predictor_*"],
};
const WEIGHTS: Consumer = Consumer {
    fixture: "cotracker3_offline_tiny",
    files: &["weights"],
    tensors: &[],
};

fn check_offline(device: &Device) {
    let (fixture, _, model) = offline_model(&MODEL, device);
    let io = fixture.tensors("io");

    let video = video_tensor(&io, "video_u8", device);
    let queries = queries_tensor(&io, "queries", device);
    let iters = as_usize(&fixture.config()["run"]["iters"], "iters");
    let trace = model.trace(video, queries, iters);

    // Every tensor MODEL declares except the inputs (`tensor_meta` panics on a name the manifest lacks).
    for &name in MODEL.tensors {
        if fixture.tensor_meta(name)["role"] == "input" {
            continue;
        }
        let expected = io.f32(name);
        let (shape, ours) = trace_tensor(&trace, name);
        assert_eq!(shape, expected.shape, "{name}: shape");
        assert_close(name, &ours, &expected.data, fixture.tolerance(name));
    }
}

deltavla_kernels::burn_device_tests! {
    fn cotracker_offline_parity(device) {
        check_offline(&device)
    }
}

/// The checkpoint's time embedding is the reference's sin/cos table over the window: sines of
/// `pos / 10000^(2i/D)` for the first half of the channels, cosines for the second (computed in f64 here).
#[test]
fn cotracker_offline_parity_time_embedding_is_the_sincos_table() {
    let fixture = Manifest::load().fixture(&WEIGHTS);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).unwrap();
    let stored = &checkpoint.tensors["time_emb"];
    let [_, window, dim]: [usize; 3] = stored.shape.clone().try_into().unwrap();
    assert_eq!(
        window,
        as_usize(
            &fixture.config_section("CoTrackerThreeBase")["window_len"],
            "window_len"
        )
    );
    let half = dim / 2;
    for t in 0..window {
        for i in 0..half {
            let omega = 1.0 / 10000f64.powf(i as f64 / half as f64);
            let angle = t as f64 * omega;
            let (sin, cos) = (
                stored.values[t * dim + i],
                stored.values[t * dim + half + i],
            );
            assert!((f64::from(sin) - angle.sin()).abs() < 1e-6, "t {t} i {i}");
            assert!((f64::from(cos) - angle.cos()).abs() < 1e-6, "t {t} i {i}");
        }
    }
}

/// The official offline and online configurations ask for exactly the keys and shapes of the official
/// checkpoints (`checkpoint_keys/cotracker3_*.json`), and for as many parameters. A listing the manifest
/// names must exist; one it does not name is not expected.
#[test]
fn cotracker_offline_and_online_key_trees_match_the_official_checkpoints() {
    let manifest = Manifest::load();
    let device = Device::flex();
    let mut checked = 0;
    for (model, cfg) in [
        ("cotracker3_offline", Cotracker3Config::official_offline()),
        ("cotracker3_online", Cotracker3Config::official_online()),
    ] {
        let Some(entry) = manifest.checkpoint_keys(model) else {
            eprintln!(
                "[deltavla tests] the manifest lists no checkpoint keys for {model}: not expected"
            );
            continue;
        };
        let listing = checkpoint_listing(model);
        let (json, theirs) = (listing.json, listing.keys);
        let ours: std::collections::BTreeMap<String, Vec<usize>> =
            Cotracker3::expected_keys(&cfg, &device)
                .into_iter()
                .collect();
        let only_ours: Vec<_> = ours.keys().filter(|k| !theirs.contains_key(*k)).collect();
        let only_theirs: Vec<_> = theirs.keys().filter(|k| !ours.contains_key(*k)).collect();
        let misshaped: Vec<_> = ours
            .iter()
            .filter(|(k, s)| theirs.get(*k).is_some_and(|t| t != *s))
            .collect();
        assert!(
            only_ours.is_empty() && only_theirs.is_empty() && misshaped.is_empty(),
            "{model}: only in the port {only_ours:?}; only in the checkpoint {only_theirs:?}; shapes differ {misshaped:?}"
        );
        assert_eq!(
            ours.len(),
            as_usize(&entry["num_state_dict_tensors"], "num_state_dict_tensors")
        );
        // The port's tensors that the listing marks as parameters (time_emb is a buffer).
        let parameters: usize = ours
            .iter()
            .filter(|(k, _)| json["keys"][k.as_str()]["kind"] == "parameter")
            .map(|(_, shape)| shape.iter().product::<usize>())
            .sum();
        assert_eq!(
            parameters,
            as_usize(&entry["num_parameters"], "num_parameters")
        );
        checked += 1;
    }
    eprintln!("[deltavla tests] CoTracker3 key trees checked: {checked}");
}

fn offline_model(consumer: &Consumer, device: &Device) -> (Fixture, Cotracker3Config, Cotracker3) {
    let fixture = Manifest::load().fixture(consumer);
    let checkpoint = Checkpoint::open(&fixture.file("weights")).unwrap();
    let cfg = config(&fixture, &checkpoint);
    let model = Cotracker3::from_checkpoint(&checkpoint, &cfg, device).unwrap();
    (fixture, cfg, model)
}

/// The predictor end to end: resize, query scaling, support grid, the model, query correction, rescaling
/// and the 0.9 visibility threshold; and the grid helper against the reference's `get_points_on_a_grid`.
fn check_predictor(device: &Device) {
    let (fixture, cfg, model) = offline_model(&PREDICTOR, device);
    let io = fixture.tensors("io");
    let size = as_usize(&fixture.config()["run"]["grid_size"], "grid_size");
    assert_grid_points(&fixture, &io, size, cfg.model_resolution);

    let video = video_tensor(&io, "predictor_video_u8", device);
    let batch = video.dims()[0];
    let queries = io.f32("predictor_queries");
    let prediction = model.predict(video, &queries.data, batch).unwrap();
    for (name, ours) in [
        ("predictor_tracks", &prediction.tracks),
        ("predictor_model_vis_raw", &prediction.raw_visibility),
    ] {
        let expected = io.f32(name);
        assert_close(name, ours, &expected.data, fixture.tolerance(name));
    }
    let expected = io.bool("predictor_visibility");
    assert_eq!(prediction.visible, expected.data, "predictor_visibility");
}

deltavla_kernels::burn_device_tests! {
    fn cotracker_offline_parity_predictor(device) {
        check_predictor(&device)
    }
}
