// CoTracker3's correlation volume, without materialising the sampled support patches. One workgroup per
// (frame m, query n): the (2r+1)² support points around the query's current position are sampled bilinearly
// (align_corners=True pixel coordinates, clamped to the border) CHUNK channels at a time into workgroup
// memory, beside the same channels of the query's own patch. Invocation (a, b), a, b < SIDE, then owns the
// SIDE × SIDE block of outputs i = a·SIDE + u, j = b·SIDE + v in registers: per channel it reads 2·SIDE
// staged values for SIDE² multiply-adds. Offsets are x-major: point k is (k / SIDE − r, k % SIDE − r).
// Bindings are all read_write (cubecl's tensors share buffers) and numbered in launch order.

const RADIUS: u32 = {{radius}}u;
const SIDE: u32 = {{side}}u;      // 2r + 1
const R2: u32 = {{r2}}u;          // SIDE²: support points per patch
const CHUNK: u32 = {{chunk}}u;    // channels staged per pass
const WG: u32 = 64u;              // ≥ R2: one invocation per output block

struct Params {
    points: u32,            // N queries
    frames_per_batch: u32,  // T: frame m belongs to batch m / T
    channels: u32,
    height: u32,
    width: u32,
    pairs: u32,             // M · N
    grid_x: u32,            // workgroups along x (pair = wid.x + wid.y · grid_x)
    _pad: u32,
}

@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> maps: array<f32>;      // [M, C, H, W]
@group(0) @binding(2) var<storage, read_write> centres: array<f32>;   // [M, N, 2] (x, y)
@group(0) @binding(3) var<storage, read_write> support: array<f32>;   // [B, N, C, R2]
@group(0) @binding(4) var<storage, read_write> volume: array<f32>;    // [M, N, R2 · R2]

var<workgroup> corner: array<vec4<u32>, R2>;   // in-plane offsets of the four bilinear taps
var<workgroup> weight: array<vec4<f32>, R2>;
var<workgroup> sampled: array<f32, R2 * CHUNK>; // [c][i]: support point i around the current position
var<workgroup> query: array<f32, R2 * CHUNK>;   // [c][j]: point j of the query's own patch

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let pair_id = wid.x + wid.y * params.grid_x;
    let valid = pair_id < params.pairs;
    // Surplus workgroups of the last grid row compute a real pair without writing it, so every invocation
    // reaches every barrier.
    let pair = min(pair_id, params.pairs - 1u);
    let n_points = params.points;
    let m = pair / n_points;
    let n = pair % n_points;
    let batch = m / params.frames_per_batch;
    let w = params.width;
    let h = params.height;
    let channels = params.channels;

    if (lid < R2) {
        let cx = centres[pair * 2u];
        let cy = centres[pair * 2u + 1u];
        let x = clamp(cx + f32(lid / SIDE) - f32(RADIUS), 0.0, f32(w - 1u));
        let y = clamp(cy + f32(lid % SIDE) - f32(RADIUS), 0.0, f32(h - 1u));
        let x0 = floor(x);
        let y0 = floor(y);
        let fx = x - x0;
        let fy = y - y0;
        let xi0 = u32(x0);
        let yi0 = u32(y0);
        let xi1 = min(xi0 + 1u, w - 1u);
        let yi1 = min(yi0 + 1u, h - 1u);
        corner[lid] = vec4<u32>(yi0 * w + xi0, yi0 * w + xi1, yi1 * w + xi0, yi1 * w + xi1);
        weight[lid] = vec4<f32>((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy);
    }
    workgroupBarrier();

    var acc: array<f32, R2>;      // [u · SIDE + v]
    let a = lid / SIDE;
    let b = lid % SIDE;
    let owns_block = lid < R2;
    let plane = h * w;
    let support_base = (batch * n_points + n) * channels * R2;
    for (var c0 = 0u; c0 < channels; c0 = c0 + CHUNK) {
        for (var slot = lid; slot < R2 * CHUNK; slot = slot + WG) {
            let c = slot / R2;
            let i = slot % R2;
            let channel = c0 + c;
            var s = 0.0;
            var q = 0.0;
            if (channel < channels) {
                let base = (m * channels + channel) * plane;
                let k = corner[i];
                let wt = weight[i];
                s = wt.x * maps[base + k.x] + wt.y * maps[base + k.y]
                    + wt.z * maps[base + k.z] + wt.w * maps[base + k.w];
                // The same slot stages point i of the query's patch (as j) for this channel.
                q = support[support_base + channel * R2 + i];
            }
            sampled[slot] = s;
            query[slot] = q;
        }
        workgroupBarrier();
        if (owns_block) {
            let depth = min(CHUNK, channels - c0);
            for (var c = 0u; c < depth; c = c + 1u) {
                var s: array<f32, SIDE>;
                var q: array<f32, SIDE>;
                for (var u = 0u; u < SIDE; u = u + 1u) {
                    s[u] = sampled[c * R2 + a * SIDE + u];
                    q[u] = query[c * R2 + b * SIDE + u];
                }
                for (var u = 0u; u < SIDE; u = u + 1u) {
                    for (var v = 0u; v < SIDE; v = v + 1u) {
                        acc[u * SIDE + v] = acc[u * SIDE + v] + s[u] * q[v];
                    }
                }
            }
        }
        workgroupBarrier();
    }
    if (valid && owns_block) {
        let out_base = pair * R2 * R2;
        for (var u = 0u; u < SIDE; u = u + 1u) {
            for (var v = 0u; v < SIDE; v = v + 1u) {
                volume[out_base + (a * SIDE + u) * R2 + b * SIDE + v] = acc[u * SIDE + v];
            }
        }
    }
}
