// Resized u8 RGB (HWC, one value per u32) -> OpenVLA's pixel_values [frames, 6, size, size]: x = v / 255 as
// torchvision's ToTensor makes it, then (x - mean) / std with DINOv2's (ImageNet) statistics for channels
// 0-2 and SigLIP's for 3-5.

struct Params {
    items: u32,      // frames * size * size
    row_items: u32,
    size: u32,
    _pad0: u32,
    dino_mean: vec4<f32>,
    dino_std: vec4<f32>,
    siglip_mean: vec4<f32>,
    siglip_std: vec4<f32>,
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
    let plane = params.size * params.size;
    let frame = item / plane;
    let p = item % plane;
    let at = (frame * plane + p) * 3u;
    let x = vec3<f32>(f32(image[at]), f32(image[at + 1u]), f32(image[at + 2u])) / 255.0;
    let dino = (x - params.dino_mean.xyz) / params.dino_std.xyz;
    let siglip = (x - params.siglip_mean.xyz) / params.siglip_std.xyz;
    let out = frame * 6u * plane + p;
    planes[out] = dino.x;
    planes[out + plane] = dino.y;
    planes[out + 2u * plane] = dino.z;
    planes[out + 3u * plane] = siglip.x;
    planes[out + 4u * plane] = siglip.y;
    planes[out + 5u * plane] = siglip.z;
}
