// Separable resample of packed u8 RGB frames into planar f32, with a per-channel affine map.
//
// The host supplies, per axis, `taps` (input index, weight) pairs for every output index (see taps.rs), so one
// kernel serves OpenCV's cubic and PyTorch's align-corners bilinear alike. One invocation = one output pixel,
// all three channels (they share the taps). Output layout: [frames, 3, out_h, out_w].

struct Params {
    items: u32,      // frames * out_h * out_w
    row_items: u32,  // invocations per row of the dispatch grid (see DispatchGrid)
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    taps_y: u32,
    taps_x: u32,
    scale: vec4<f32>,   // out = resampled * scale + offset, per channel (xyz)
    offset: vec4<f32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> pixels: array<u32>;   // u8 RGB HWC frames, 4 bytes per word
@group(0) @binding(2) var<storage, read> y_index: array<u32>;
@group(0) @binding(3) var<storage, read> y_weight: array<f32>;
@group(0) @binding(4) var<storage, read> x_index: array<u32>;
@group(0) @binding(5) var<storage, read> x_weight: array<f32>;
@group(0) @binding(6) var<storage, read_write> planes: array<f32>;

fn byte_at(i: u32) -> f32 {
    return f32((pixels[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
}

fn rgb_at(i: u32) -> vec3<f32> {
    return vec3<f32>(byte_at(i), byte_at(i + 1u), byte_at(i + 2u));
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let ox = item % params.out_w;
    let oy = (item / params.out_w) % params.out_h;
    let frame = item / (params.out_w * params.out_h);
    let frame_base = frame * params.in_h * params.in_w * 3u;

    // Rows first, then columns, as the separable CPU references do.
    var acc = vec3<f32>(0.0);
    for (var ty = 0u; ty < params.taps_y; ty = ty + 1u) {
        let iy = y_index[oy * params.taps_y + ty];
        let wy = y_weight[oy * params.taps_y + ty];
        let row_base = frame_base + iy * params.in_w * 3u;
        var row = vec3<f32>(0.0);
        for (var tx = 0u; tx < params.taps_x; tx = tx + 1u) {
            let ix = x_index[ox * params.taps_x + tx];
            let wx = x_weight[ox * params.taps_x + tx];
            row = row + wx * rgb_at(row_base + ix * 3u);
        }
        acc = acc + wy * row;
    }

    let plane = params.out_h * params.out_w;
    let out = frame * 3u * plane + oy * params.out_w + ox;
    let mapped = acc * params.scale.xyz + params.offset.xyz;
    planes[out] = mapped.x;
    planes[out + plane] = mapped.y;
    planes[out + 2u * plane] = mapped.z;
}
