//! The nearest-code op on Burn's cubecl backend: `wgsl/vq_nearest.wgsl` on the tensors' own buffers, every
//! group in one dispatch.

use burn::backend::ops::IntTensorOps;
use burn::backend::wgpu::{CubeBackend, CubeTensor};
use burn::backend::{
    get_or_init_device_settings,
    tensor::{FloatTensor, IntTensor},
    DType, TensorMetadata,
};

use super::nearest::MAX_DIM;
use super::nearest_op::VqBackend;
use crate::cube_wgsl::{bindable, empty_f32, grid_for_items, launch, upload, WgslKernel};

const NEAREST: WgslKernel = WgslKernel {
    name: "vq_nearest",
    parts: &[include_str!("../wgsl/vq_nearest.wgsl")],
    row_buffers: &["z", "codebook", "quantized"],
    workgroup: 64,
};

/// Rows each invocation owns: each code it reads from workgroup memory serves that many dot products. At
/// most 64 vec4 of rows per invocation (8 rows at D = 32, 2 at D = 128), measured on lavapipe (D = 32:
/// 1, 2, 4, 8 rows gave 0.90×, 1.23×, 1.87×, 1.88× plain Burn at N = 65,536, K = 512); a GPU's register
/// file may want fewer, not yet measured.
fn rows_per_invocation(d4: u32) -> u32 {
    (64 / d4.max(1)).clamp(1, 8)
}

/// `Params` of vq_nearest.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    codes: u32,
    dim: u32,
    row_items: u32,
    groups: u32,
    group_workgroups: u32,
    code_first: u32,
    code_end: u32,
    pad: [u32; 2],
}

/// Codes one dispatch walks at most; a larger codebook is split over dispatches that carry each row's best
/// code between them (vq_nearest.wgsl), because lavapipe ends all of a shader invocation's loops once they
/// have run 65,535 iterations together, silently: at K = 100,000 (one dispatch) every row got a code from
/// the first 64k, while K = 40,000 was right. 16,384 codes leave a factor of 4.
const CODES_PER_DISPATCH: usize = 16_384;

impl VqBackend for CubeBackend {
    fn vq_nearest_code(
        z: FloatTensor<Self>,
        codebook: FloatTensor<Self>,
        groups: usize,
        with_distances: bool,
    ) -> (
        IntTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        let (z, codebook) = (bindable(z), bindable(codebook));
        let (n, d, k) = (z.shape()[0], z.shape()[1], codebook.shape()[0]);
        assert!(d <= MAX_DIM, "vq_nearest: dimension {d} exceeds {MAX_DIM}");
        // Per group: its rows and codes (the entry point checked that both divide evenly).
        let (group_rows, group_codes) = (n / groups, k / groups);
        let client = z.client.clone();
        let d4 = d.div_ceil(4) as u32;
        let rows_per_invocation = rows_per_invocation(d4);
        let workgroup = u64::from(NEAREST.workgroup);
        let group_workgroups =
            (group_rows as u64).div_ceil(workgroup * u64::from(rows_per_invocation));
        let (grid, row_items) = grid_for_items(
            groups as u64 * group_workgroups * workgroup,
            NEAREST.workgroup,
        );
        let params = Params {
            rows: group_rows as u32,
            codes: group_codes as u32,
            dim: d as u32,
            row_items,
            groups: groups as u32,
            group_workgroups: group_workgroups as u32,
            code_first: 0,
            code_end: 0,
            pad: [0; 2],
        };
        let indices_handle = client.empty(n * 4);
        let quantized = empty_f32(&z, &[n, d]);
        let error = empty_f32(&z, &[n]);
        let distance_shape = if with_distances {
            [n, group_codes]
        } else {
            [1, 1]
        };
        let distances = empty_f32(&z, &distance_shape);
        let passes = group_codes.div_ceil(CODES_PER_DISPATCH);
        // Each row's best code and distance between passes: two u32 per row.
        let carry = empty_f32(&z, &[2 * if passes > 1 { n } else { 1 }]);
        // The passes run in submission order, each continuing the walk of the one before.
        for pass in 0..passes {
            let first = pass * CODES_PER_DISPATCH;
            let params = upload(
                &client,
                &[Params {
                    code_first: first as u32,
                    code_end: group_codes.min(first + CODES_PER_DISPATCH) as u32,
                    ..params
                }],
            );
            launch(
                &client,
                NEAREST,
                vec![
                    ("d4", d4),
                    ("chunk_vec4s", 32 * d4),
                    ("rows_per_invocation", rows_per_invocation),
                    ("write_distances", u32::from(with_distances)),
                ],
                grid,
                &[
                    &params,
                    &z.handle,
                    &codebook.handle,
                    &indices_handle,
                    &quantized.handle,
                    &error.handle,
                    &distances.handle,
                    &carry.handle,
                ],
            );
        }
        let indices = CubeTensor::new_contiguous(
            client,
            z.device.clone(),
            burn::tensor::Shape::new([n]),
            indices_handle,
            DType::U32,
        );
        let int_dtype = get_or_init_device_settings::<Self>(&z.device).int_dtype;
        let indices = if DType::from(int_dtype) == DType::U32 {
            indices
        } else {
            Self::int_cast(indices, int_dtype)
        };
        (indices, quantized, error, distances)
    }
}
