//! The op on Burn's cubecl backend: `wgsl/pil_canvas_tensor.wgsl` twice on the frames tensor's own device, in
//! Pillow's pass order — the first pass into an intermediate of byte values, the second into the canvas.

use burn::backend::wgpu::{CubeBackend, CubeTensor};
use burn::backend::{tensor::FloatTensor, TensorMetadata};

use super::op::{PilCanvas, PilCanvasBackend};
use crate::cube_wgsl::{bindable, empty_f32, grid_for_items, launch, upload, WgslKernel};
use crate::taps::AxisTaps;

const PASS: WgslKernel = WgslKernel {
    name: "pil_canvas_tensor",
    parts: &[include_str!("../wgsl/pil_canvas_tensor.wgsl")],
    row_buffers: &[],
    workgroup: WORKGROUP,
};
const WORKGROUP: u32 = 64;

/// `Params` of pil_canvas_tensor.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    items: u32,
    row_items: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    taps: u32,
    vertical: u32,
    canvas: u32,
    pad: [u32; 3],
    mean: [f32; 4],
    std: [f32; 4],
}

/// One pass: `input` holds `[n, in_h, in_w, 3]`; the pass resizes along `taps`' axis into `output`,
/// which has `items` invocations' worth of room (`canvas` 0: `[n, out_h, out_w, 3]` bytes; else the canvas).
struct Pass<'a> {
    input: &'a CubeTensor,
    taps: &'a AxisTaps<i32>,
    vertical: bool,
    in_size: (usize, usize),
    out_size: (usize, usize),
    canvas: usize,
}

impl PilCanvasBackend for CubeBackend {
    fn pil_canvas(frames: FloatTensor<Self>, spec: PilCanvas) -> FloatTensor<Self> {
        let frames = bindable(frames);
        let n = frames.shape()[0];
        let (in_h, in_w) = (spec.rows.input_len, spec.cols.input_len);
        let (out_h, out_w) = (spec.rows.output_len, spec.cols.output_len);
        let (vertical_first, mid_size) = (spec.vertical_first(), spec.mid_size());
        let mid = empty_f32(&frames, &[n, mid_size.0, mid_size.1, 3]);
        let (first_taps, second_taps) = if vertical_first {
            (&spec.rows, &spec.cols)
        } else {
            (&spec.cols, &spec.rows)
        };
        run_pass(
            &spec,
            n,
            Pass {
                input: &frames,
                taps: first_taps,
                vertical: vertical_first,
                in_size: (in_h, in_w),
                out_size: mid_size,
                canvas: 0,
            },
            &mid,
        );
        let planes = empty_f32(&frames, &spec.output_shape(n));
        run_pass(
            &spec,
            n,
            Pass {
                input: &mid,
                taps: second_taps,
                vertical: !vertical_first,
                in_size: mid_size,
                out_size: (out_h, out_w),
                canvas: spec.canvas,
            },
            &planes,
        );
        planes
    }
}

fn run_pass(spec: &PilCanvas, n: usize, pass: Pass<'_>, output: &CubeTensor) {
    let items = if pass.canvas == 0 {
        n * pass.out_size.0 * pass.out_size.1
    } else {
        n * pass.canvas * pass.canvas
    } as u64;
    let (grid, row_items) = grid_for_items(items, WORKGROUP);
    let client = pass.input.client.clone();
    let [m0, m1, m2] = spec.mean;
    let [s0, s1, s2] = spec.std;
    let params = upload(
        &client,
        &[Params {
            items: items as u32,
            row_items,
            in_h: pass.in_size.0 as u32,
            in_w: pass.in_size.1 as u32,
            out_h: pass.out_size.0 as u32,
            out_w: pass.out_size.1 as u32,
            taps: pass.taps.taps as u32,
            vertical: u32::from(pass.vertical),
            canvas: pass.canvas as u32,
            pad: [0; 3],
            mean: [m0, m1, m2, 0.0],
            std: [s0, s1, s2, 1.0],
        }],
    );
    let index = upload(&client, &pass.taps.index);
    let weight = upload(&client, &pass.taps.weight);
    launch(
        &client,
        PASS,
        Vec::new(),
        grid,
        &[&params, &pass.input.handle, &index, &weight, &output.handle],
    );
}
