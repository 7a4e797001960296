//! The resample on Burn's cubecl backend: `wgsl/resample_planar_tensor.wgsl` on the frames tensor's own
//! device, one invocation per output pixel.

use burn::backend::wgpu::CubeBackend;
use burn::backend::{tensor::FloatTensor, TensorMetadata};

use super::op::{PlanarResample, PlanarResampleBackend};
use crate::cube_wgsl::{bindable, empty_f32, grid_for_items, launch, upload, WgslKernel};

const RESAMPLE: WgslKernel = WgslKernel {
    name: "resample_planar_tensor",
    parts: &[include_str!("../wgsl/resample_planar_tensor.wgsl")],
    row_buffers: &[],
    workgroup: WORKGROUP,
};
const WORKGROUP: u32 = 64;

/// `Params` of resample_planar_tensor.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    items: u32,
    row_items: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    row_taps: u32,
    col_taps: u32,
    scale: [f32; 4],
    offset: [f32; 4],
}

impl PlanarResampleBackend for CubeBackend {
    fn resample_to_planar(frames: FloatTensor<Self>, spec: PlanarResample) -> FloatTensor<Self> {
        let frames = bindable(frames);
        let n = frames.shape()[0];
        let out_shape = spec.output_shape(n);
        let items = (n * out_shape[2] * out_shape[3]) as u64;
        let (grid, row_items) = grid_for_items(items, WORKGROUP);
        let client = frames.client.clone();
        let [s0, s1, s2] = spec.affine.scale;
        let [o0, o1, o2] = spec.affine.offset;
        let params = upload(
            &client,
            &[Params {
                items: items as u32,
                row_items,
                in_h: spec.rows.input_len as u32,
                in_w: spec.cols.input_len as u32,
                out_h: out_shape[2] as u32,
                out_w: out_shape[3] as u32,
                row_taps: spec.rows.taps as u32,
                col_taps: spec.cols.taps as u32,
                scale: [s0, s1, s2, 0.0],
                offset: [o0, o1, o2, 0.0],
            }],
        );
        let row_index = upload(&client, &spec.rows.index);
        let row_weight = upload(&client, &spec.rows.weight);
        let col_index = upload(&client, &spec.cols.index);
        let col_weight = upload(&client, &spec.cols.weight);
        let planes = empty_f32(&frames, &out_shape);
        launch(
            &client,
            RESAMPLE,
            Vec::new(),
            grid,
            &[
                &params,
                &frames.handle,
                &row_index,
                &row_weight,
                &col_index,
                &col_weight,
                &planes.handle,
            ],
        );
        planes
    }
}
