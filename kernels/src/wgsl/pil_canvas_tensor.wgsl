// One pass of Pillow's 8-bit separable resize over f32 byte values (Burn tensors are f32), bit-exact:
// 22-bit fixed-point weights from the host, accumulation in i32 from 1 << 21 (round half up), shift right by
// 22, clamp to 0..255 — as pil_resample_u8.wgsl and Pillow do. The first pass writes the intermediate picture
// as byte values ([frames, out_h, out_w, 3]); the second (`canvas` > 0) writes SAM's model input
// ([frames, 3, canvas, canvas]): (x - mean) / std inside the resized picture, 0 in the padding right and below.

struct Params {
    items: u32,      // invocations: frames * out_h * out_w, or frames * canvas * canvas for the last pass
    row_items: u32,
    in_h: u32,       // this pass's input picture
    in_w: u32,
    out_h: u32,      // this pass's output picture
    out_w: u32,
    taps: u32,
    vertical: u32,   // 1: the taps run along y (out_w == in_w); 0: along x (out_h == in_h)
    canvas: u32,     // 0: write byte values; else the side of the normalised, padded output
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    mean: vec4<f32>,
    stddev: vec4<f32>,
}

// cubecl binds every buffer as read_write storage, so that is how they are declared.
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> input_values: array<f32>;
@group(0) @binding(2) var<storage, read_write> tap_index: array<u32>;
@group(0) @binding(3) var<storage, read_write> tap_weight: array<i32>;
@group(0) @binding(4) var<storage, read_write> output_values: array<f32>;

const PRECISION_BITS: u32 = 22u;

fn to_byte(acc: i32) -> f32 {
    return f32(clamp(acc >> PRECISION_BITS, 0, 255));
}

// The resized RGB value at (frame, y, x) of this pass's output.
fn resized(frame: u32, y: u32, x: u32) -> vec3<f32> {
    var acc = vec3<i32>(1 << (PRECISION_BITS - 1u));
    let out_index = select(x, y, params.vertical == 1u);
    for (var t = 0u; t < params.taps; t = t + 1u) {
        let i = tap_index[out_index * params.taps + t];
        let w = tap_weight[out_index * params.taps + t];
        let sy = select(y, i, params.vertical == 1u);
        let sx = select(i, x, params.vertical == 1u);
        let p = ((frame * params.in_h + sy) * params.in_w + sx) * 3u;
        let rgb = vec3<i32>(
            i32(input_values[p]),
            i32(input_values[p + 1u]),
            i32(input_values[p + 2u])
        );
        acc = acc + w * rgb;
    }
    return vec3<f32>(to_byte(acc.x), to_byte(acc.y), to_byte(acc.z));
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    if (params.canvas == 0u) {
        let x = item % params.out_w;
        let y = (item / params.out_w) % params.out_h;
        let frame = item / (params.out_w * params.out_h);
        let value = resized(frame, y, x);
        let out = item * 3u;
        output_values[out] = value.x;
        output_values[out + 1u] = value.y;
        output_values[out + 2u] = value.z;
        return;
    }
    let side = params.canvas;
    let x = item % side;
    let y = (item / side) % side;
    let frame = item / (side * side);
    var value = vec3<f32>(0.0);
    if (x < params.out_w && y < params.out_h) {
        value = (resized(frame, y, x) - params.mean.xyz) / params.stddev.xyz;
    }
    let plane = side * side;
    let out = frame * 3u * plane + y * side + x;
    output_values[out] = value.x;
    output_values[out + plane] = value.y;
    output_values[out + 2u * plane] = value.z;
}
