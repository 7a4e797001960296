// Interleaved u8 RGB (one value per u32) -> planar f32 on a square canvas: (x - mean) / std inside the image,
// 0 in the padding to the right and below, as SAM's preprocess pads after normalising.
// Output layout: [frames, 3, canvas, canvas].

struct Params {
    items: u32,      // frames * canvas * canvas
    row_items: u32,
    height: u32,     // image size inside the canvas
    width: u32,
    canvas: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    mean: vec4<f32>,
    stddev: vec4<f32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> image: array<u32>;
@group(0) @binding(2) var<storage, read_write> planes: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let x = item % params.canvas;
    let y = (item / params.canvas) % params.canvas;
    let frame = item / (params.canvas * params.canvas);
    var value = vec3<f32>(0.0);
    if (x < params.width && y < params.height) {
        let p = ((frame * params.height + y) * params.width + x) * 3u;
        let rgb = vec3<f32>(f32(image[p]), f32(image[p + 1u]), f32(image[p + 2u]));
        value = (rgb - params.mean.xyz) / params.stddev.xyz;
    }
    let plane = params.canvas * params.canvas;
    let out = frame * 3u * plane + y * params.canvas + x;
    planes[out] = value.x;
    planes[out + plane] = value.y;
    planes[out + 2u * plane] = value.z;
}
