// Grey-level image pyramids for the Lucas–Kanade tracker.
// `gray`: planar RGB frames (0..255) -> level 0 (0.299 R + 0.587 G + 0.114 B).
// `halve`: level l-1 -> level l by averaging 2x2 blocks (the last row/column is repeated for odd sizes).
// Layout: each frame holds all its levels back to back (`frame_stride` floats per frame).

struct Params {
    items: u32,
    row_items: u32,
    frame_stride: u32,
    src_offset: u32,   // offset of the source level inside a frame (halve) / unused (gray)
    dst_offset: u32,   // offset of the level written inside a frame
    src_w: u32,
    src_h: u32,
    dst_w: u32,
    dst_h: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> planes: array<f32>;        // [frames, 3, h, w] (gray only)
@group(0) @binding(2) var<storage, read_write> pyramid: array<f32>;

@compute @workgroup_size(64)
fn gray(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let plane = params.dst_w * params.dst_h;
    let frame = item / plane;
    let pixel = item % plane;
    let base = frame * 3u * plane + pixel;
    let value = 0.299 * planes[base] + 0.587 * planes[base + plane] + 0.114 * planes[base + 2u * plane];
    pyramid[frame * params.frame_stride + params.dst_offset + pixel] = value;
}

@compute @workgroup_size(64)
fn halve(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let plane = params.dst_w * params.dst_h;
    let frame = item / plane;
    let x = (item % plane) % params.dst_w;
    let y = (item % plane) / params.dst_w;
    let x0 = min(2u * x, params.src_w - 1u);
    let x1 = min(2u * x + 1u, params.src_w - 1u);
    let y0 = min(2u * y, params.src_h - 1u);
    let y1 = min(2u * y + 1u, params.src_h - 1u);
    let src = frame * params.frame_stride + params.src_offset;
    let sum = (pyramid[src + y0 * params.src_w + x0] + pyramid[src + y0 * params.src_w + x1])
        + (pyramid[src + y1 * params.src_w + x0] + pyramid[src + y1 * params.src_w + x1]);
    pyramid[frame * params.frame_stride + params.dst_offset + y * params.dst_w + x] = 0.25 * sum;
}
