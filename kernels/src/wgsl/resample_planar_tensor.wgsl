// The separable resample of resample_f32.wgsl, as one pass on Burn's cubecl runtime: RGB frames held as f32
// byte values [frames, in_h, in_w, 3] → planar [frames, 3, out_h, out_w], mapped per channel. Each
// invocation owns one output pixel. It sums every row tap's horizontal pass in the column-tap order, then
// weights the rows in the row-tap order: the operations the two-pass kernel performs, in its order, so both
// give the same values without a [frames, in_h, out_w, 3] intermediate. Bindings are all read_write
// (cubecl binds them so) and numbered in launch order.

struct Params {
    items: u32,      // output pixels: frames · out_h · out_w
    row_items: u32,  // invocations per row of the dispatch grid
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    row_taps: u32,
    col_taps: u32,
    scale: vec4<f32>,   // out = resampled * scale + offset, per channel (xyz)
    offset: vec4<f32>,
}

@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> frames: array<f32>;
@group(0) @binding(2) var<storage, read_write> row_index: array<u32>;
@group(0) @binding(3) var<storage, read_write> row_weight: array<f32>;
@group(0) @binding(4) var<storage, read_write> col_index: array<u32>;
@group(0) @binding(5) var<storage, read_write> col_weight: array<f32>;
@group(0) @binding(6) var<storage, read_write> planes: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let ox = item % params.out_w;
    let oy = (item / params.out_w) % params.out_h;
    let frame = item / (params.out_w * params.out_h);
    var acc = vec3<f32>(0.0);
    for (var r = 0u; r < params.row_taps; r = r + 1u) {
        let iy = row_index[oy * params.row_taps + r];
        let wy = row_weight[oy * params.row_taps + r];
        let row_base = (frame * params.in_h + iy) * params.in_w;
        var row = vec3<f32>(0.0);
        for (var c = 0u; c < params.col_taps; c = c + 1u) {
            let ix = col_index[ox * params.col_taps + c];
            let wx = col_weight[ox * params.col_taps + c];
            let p = (row_base + ix) * 3u;
            row = row + wx * vec3<f32>(frames[p], frames[p + 1u], frames[p + 2u]);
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
