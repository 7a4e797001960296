//! What the CoTracker3 parity tests share: the model's sizes from a fixture's manifest config.

use burn::prelude::*;
use deltavla_kernels::testing::assert_close;
use deltavla_kernels::testing::fixtures::{as_usize, Fixture, TensorFile};
use deltavla_models::{
    Checkpoint, Cotracker3Config, CotrackerEncoderConfig, TrackTrace, UpdateFormerConfig,
};
use serde_json::Value;

pub fn config(fixture: &Fixture, checkpoint: &Checkpoint) -> Cotracker3Config {
    let base = fixture.config_section("CoTrackerThreeBase");
    let former = fixture.config_section("updateformer");
    let corr = fixture.config_section("corr_mlp");
    let fnet = fixture.config_section("fnet");
    let get = |v: &Value, k: &str| as_usize(&v[k], k);
    let resolution = base["model_resolution"].as_array().unwrap();
    assert_eq!(base["add_space_attn"], true);
    assert_eq!(base["linear_layer_for_vis_conf"], true);
    let mut encoder =
        CotrackerEncoderConfig::detect(checkpoint, "fnet", get(fnet, "stride")).unwrap();
    assert_eq!(encoder.output_dim, get(base, "latent_dim"));
    assert_eq!(encoder.input_dim, get(fnet, "input_dim"));
    encoder.stride = get(base, "stride");
    let cfg = Cotracker3Config {
        encoder,
        update: UpdateFormerConfig {
            input_dim: get(former, "input_dim"),
            hidden: get(former, "hidden_size"),
            heads: get(former, "num_heads"),
            time_depth: get(former, "time_depth"),
            space_depth: get(former, "space_depth"),
            mlp_ratio: former["mlp_ratio"].as_f64().unwrap(),
            virtual_tracks: get(former, "num_virtual_tracks"),
        },
        window_len: get(base, "window_len"),
        corr_radius: get(base, "corr_radius"),
        corr_levels: get(base, "corr_levels"),
        corr_hidden: get(corr, "hidden_features"),
        corr_out: get(corr, "out_features"),
        model_resolution: [
            as_usize(&resolution[0], "model_resolution"),
            as_usize(&resolution[1], "model_resolution"),
        ],
    };
    assert_eq!(cfg.patch().pow(4), get(corr, "in_features"));
    cfg
}

/// A uint8 video `[B, T, 3, H, W]` of the fixture, as f32 0..255 on `device`.
pub fn video_tensor(io: &TensorFile, name: &str, device: &Device) -> Tensor<5> {
    let video = io.u8(name);
    let shape: [usize; 5] = video.shape.clone().try_into().unwrap();
    let values: Vec<f32> = video.data.iter().map(|&v| f32::from(v)).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Queries `[B, N, 3]` (t, x, y) of the fixture on `device`.
pub fn queries_tensor(io: &TensorFile, name: &str, device: &Device) -> Tensor<3> {
    let queries = io.f32(name);
    let shape: [usize; 3] = queries.shape.clone().try_into().unwrap();
    Tensor::from_data(TensorData::new(queries.data, shape), device)
}

/// The fixture's `grid_points` against `points_on_a_grid(size, …)` over the model resolution.
pub fn assert_grid_points(fixture: &Fixture, io: &TensorFile, size: usize, resolution: [usize; 2]) {
    let grid = io.f32("grid_points");
    let ours: Vec<f32> =
        deltavla_models::points_on_a_grid(size, resolution[0], resolution[1]).concat();
    assert_close(
        "grid_points",
        &ours,
        &grid.data,
        fixture.tolerance("grid_points"),
    );
}

/// The trace's tensor under a fixture name (without a mode prefix such as `sliding_`): its shape and values.
/// Per-level tensors are frame 0 of batch element 0, stacked over levels.
pub fn trace_tensor(trace: &TrackTrace, name: &str) -> (Vec<usize>, Vec<f32>) {
    let [_, c, h, w] = trace.features.dims();
    let per_level = |tensors: &[Tensor<4>]| -> Tensor<3> {
        // [B, T, N, K] per level → frame 0 of batch 0: [levels, N, K].
        Tensor::cat(
            tensors
                .iter()
                .map(|t| {
                    let [_, _, n, k] = t.dims();
                    t.clone().slice([0..1, 0..1, 0..n, 0..k]).reshape([1, n, k])
                })
                .collect(),
            0,
        )
    };
    let values = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let (shape, data) = match name {
            "fnet_frame0" => {
                let t = trace.features.clone().slice([0..1, 0..c, 0..h, 0..w]);
                (t.dims().to_vec(), t.into_data())
            }
            "time_emb_used" => (
                trace.time_embedding.dims().to_vec(),
                trace.time_embedding.clone().into_data(),
            ),
            "corr_mlp_in_iter0" => {
                let t = per_level(&trace.corr_in);
                (t.dims().to_vec(), t.into_data())
            }
            "corr_mlp_out_iter0" => {
                let t = per_level(&trace.corr_out);
                (t.dims().to_vec(), t.into_data())
            }
            "updateformer_in_iter0" => (
                trace.update_in.dims().to_vec(),
                trace.update_in.clone().into_data(),
            ),
            "updateformer_out_iter0" => (
                trace.update_out.dims().to_vec(),
                trace.update_out.clone().into_data(),
            ),
            "coords" => (
                trace.coords.dims().to_vec(),
                trace.coords.clone().into_data(),
            ),
            "vis" => (
                trace.visibility.dims().to_vec(),
                trace.visibility.clone().into_data(),
            ),
            "conf" => (
                trace.confidence.dims().to_vec(),
                trace.confidence.clone().into_data(),
            ),
            other => panic!("{other}: not produced by the port"),
        };
        (shape, data.try_into_vec::<f32>().unwrap())
    };
    values(name)
}
