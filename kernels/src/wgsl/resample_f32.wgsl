// Separable resample of packed u8 RGB frames into planar f32, with a per-channel affine map.
//
// The host supplies, per axis, `taps` (input index, weight) pairs for every output index (see taps.rs), so one
// pair of kernels serves OpenCV's cubic and PyTorch's align-corners bilinear alike. `horizontal` runs first
// (rows: [frames, in_h, out_w, 3] interleaved f32), then `vertical` writes [frames, 3, out_h, out_w] — the
// order OpenCV uses, and half the multiply-adds of a direct 2-D gather for 4 × 4 taps.

struct Params {
    items: u32,      // output pixels of this pass
    row_items: u32,  // invocations per row of the dispatch grid (see DispatchGrid)
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    taps: u32,
    _pad: u32,
    scale: vec4<f32>,   // vertical: out = resampled * scale + offset, per channel (xyz)
    offset: vec4<f32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> pixels: array<u32>;   // horizontal: u8 RGB HWC frames, 4 per word
@group(0) @binding(2) var<storage, read> tap_index: array<u32>;
@group(0) @binding(3) var<storage, read> tap_weight: array<f32>;
@group(0) @binding(4) var<storage, read_write> rows: array<f32>;   // horizontal writes, vertical reads
@group(0) @binding(5) var<storage, read_write> planes: array<f32>; // vertical writes

fn byte_at(i: u32) -> f32 {
    return f32((pixels[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
}

@compute @workgroup_size(64)
fn horizontal(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let ox = item % params.out_w;
    let row = item / params.out_w;   // frame * in_h + y
    let row_base = row * params.in_w * 3u;
    var acc = vec3<f32>(0.0);
    for (var t = 0u; t < params.taps; t = t + 1u) {
        let ix = tap_index[ox * params.taps + t];
        let w = tap_weight[ox * params.taps + t];
        let p = row_base + ix * 3u;
        acc = acc + w * vec3<f32>(byte_at(p), byte_at(p + 1u), byte_at(p + 2u));
    }
    rows[item * 3u] = acc.x;
    rows[item * 3u + 1u] = acc.y;
    rows[item * 3u + 2u] = acc.z;
}

@compute @workgroup_size(64)
fn vertical(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let ox = item % params.out_w;
    let oy = (item / params.out_w) % params.out_h;
    let frame = item / (params.out_w * params.out_h);
    var acc = vec3<f32>(0.0);
    for (var t = 0u; t < params.taps; t = t + 1u) {
        let iy = tap_index[oy * params.taps + t];
        let w = tap_weight[oy * params.taps + t];
        let p = ((frame * params.in_h + iy) * params.out_w + ox) * 3u;
        acc = acc + w * vec3<f32>(rows[p], rows[p + 1u], rows[p + 2u]);
    }
    let plane = params.out_h * params.out_w;
    let out = frame * 3u * plane + oy * params.out_w + ox;
    let mapped = acc * params.scale.xyz + params.offset.xyz;
    planes[out] = mapped.x;
    planes[out + plane] = mapped.y;
    planes[out + 2u * plane] = mapped.z;
}
