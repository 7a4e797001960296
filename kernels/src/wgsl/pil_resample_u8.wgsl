// Pillow's 8-bit separable resample (Image.resize with a convolution filter), bit-exact.
//
// Weights are 22-bit fixed point computed on the host (taps.rs). Each pass accumulates in i32 starting from
// 1 << 21 (round half up), shifts right by 22 and clamps to 0..255, exactly like Pillow; the second pass reads
// the first one's rounded u8 result, as Pillow does. The host picks Pillow's pass order (usually horizontal
// first; vertical first when the height shrinks much more than the width).
// Values are RGB, interleaved. The first pass reads the frames packed 4 bytes per word (`packed_input` = 1);
// every other buffer holds one value per u32 word.

struct Params {
    items: u32,      // output pixels of this pass
    row_items: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    taps: u32,
    packed_input: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> input_values: array<u32>;
@group(0) @binding(2) var<storage, read> tap_index: array<u32>;
@group(0) @binding(3) var<storage, read> tap_weight: array<i32>;
@group(0) @binding(4) var<storage, read_write> output_values: array<u32>;

const PRECISION_BITS: u32 = 22u;

fn packed_byte(i: u32) -> i32 {
    return i32((input_values[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
}

fn sample(i: u32) -> i32 {
    if (params.packed_input == 1u) {
        return packed_byte(i);
    }
    return i32(input_values[i]);
}

fn to_u8(acc: i32) -> u32 {
    return u32(clamp(acc >> PRECISION_BITS, 0, 255));
}

// [frames, rows, in_w, 3] -> [frames, rows, out_w, 3]   (rows = in_h = out_h here)
@compute @workgroup_size(64)
fn horizontal(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let ox = item % params.out_w;
    let row = item / params.out_w;   // frame * in_h + y
    let row_base = row * params.in_w * 3u;
    var acc = vec3<i32>(1 << (PRECISION_BITS - 1u));
    for (var t = 0u; t < params.taps; t = t + 1u) {
        let ix = tap_index[ox * params.taps + t];
        let w = tap_weight[ox * params.taps + t];
        let p = row_base + ix * 3u;
        acc = acc + w * vec3<i32>(sample(p), sample(p + 1u), sample(p + 2u));
    }
    let out = item * 3u;
    output_values[out] = to_u8(acc.x);
    output_values[out + 1u] = to_u8(acc.y);
    output_values[out + 2u] = to_u8(acc.z);
}

// [frames, in_h, cols, 3] -> [frames, out_h, cols, 3]   (cols = in_w = out_w here)
@compute @workgroup_size(64)
fn vertical(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let ox = item % params.out_w;
    let oy = (item / params.out_w) % params.out_h;
    let frame = item / (params.out_w * params.out_h);
    var acc = vec3<i32>(1 << (PRECISION_BITS - 1u));
    for (var t = 0u; t < params.taps; t = t + 1u) {
        let iy = tap_index[oy * params.taps + t];
        let w = tap_weight[oy * params.taps + t];
        let p = ((frame * params.in_h + iy) * params.in_w + ox) * 3u;
        acc = acc + w * vec3<i32>(sample(p), sample(p + 1u), sample(p + 2u));
    }
    let out = item * 3u;
    output_values[out] = to_u8(acc.x);
    output_values[out + 1u] = to_u8(acc.y);
    output_values[out + 2u] = to_u8(acc.z);
}
