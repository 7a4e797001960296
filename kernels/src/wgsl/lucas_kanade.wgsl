// Pyramidal Lucas–Kanade (Bouguet's formulation): one invocation tracks one query point for one frame pair,
// coarse to fine, Gauss–Newton iterations per level on a (2r+1)² window, bilinear sampling with clamped borders.
// Output per (pair, query): displacement (x, y) in level-0 pixels, a visibility flag, and the final mean
// absolute residual.

const MAX_LEVELS: u32 = 6u;
const MAX_WINDOW: u32 = 225u;   // (2·7 + 1)², radius ≤ 7

struct Level {
    offset: u32,
    width: u32,
    height: u32,
    _pad: u32,
}

struct Params {
    items: u32,          // pairs * queries
    row_items: u32,
    queries: u32,
    frame_stride: u32,
    levels: u32,
    radius: i32,
    iterations: u32,
    _pad0: u32,
    epsilon: f32,        // stop when the update is shorter than this (level pixels)
    min_eigen: f32,      // minimum normalised eigenvalue of the structure tensor at level 0
    max_residual: f32,   // maximum mean |I − J| (grey levels) at level 0
    _pad1: f32,
    level: array<Level, 6>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> pyramid: array<f32>;
@group(0) @binding(2) var<storage, read> pairs: array<u32>;      // (from frame, to frame) per pair
@group(0) @binding(3) var<storage, read> queries: array<f32>;    // (x, y) per query, level-0 pixels
@group(0) @binding(4) var<storage, read_write> displacement: array<f32>;
@group(0) @binding(5) var<storage, read_write> visible: array<u32>;
@group(0) @binding(6) var<storage, read_write> residual: array<f32>;

fn sample(frame: u32, l: u32, x: f32, y: f32) -> f32 {
    let info = params.level[l];
    let w = info.width;
    let h = info.height;
    let xc = clamp(x, 0.0, f32(w - 1u));
    let yc = clamp(y, 0.0, f32(h - 1u));
    let x0 = floor(xc);
    let y0 = floor(yc);
    let fx = xc - x0;
    let fy = yc - y0;
    let ix0 = u32(x0);
    let iy0 = u32(y0);
    let ix1 = min(ix0 + 1u, w - 1u);
    let iy1 = min(iy0 + 1u, h - 1u);
    let base = frame * params.frame_stride + info.offset;
    let top = (1.0 - fx) * pyramid[base + iy0 * w + ix0] + fx * pyramid[base + iy0 * w + ix1];
    let bottom = (1.0 - fx) * pyramid[base + iy1 * w + ix0] + fx * pyramid[base + iy1 * w + ix1];
    return (1.0 - fy) * top + fy * bottom;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x + gid.y * params.row_items;
    if (item >= params.items) {
        return;
    }
    let pair = item / params.queries;
    let query = item % params.queries;
    let from_frame = pairs[2u * pair];
    let to_frame = pairs[2u * pair + 1u];
    let q = vec2<f32>(queries[2u * query], queries[2u * query + 1u]);
    let r = params.radius;

    var window_i: array<f32, MAX_WINDOW>;
    var window_gx: array<f32, MAX_WINDOW>;
    var window_gy: array<f32, MAX_WINDOW>;

    var guess = vec2<f32>(0.0);
    var flow = vec2<f32>(0.0);
    var min_eigen = 0.0;
    var mean_residual = 0.0;
    var l = params.levels;
    loop {
        if (l == 0u) {
            break;
        }
        l = l - 1u;
        let scale = 1.0 / f32(1u << l);
        let p = q * scale;

        // Template window and its gradients (central differences of bilinear samples).
        var gxx = 0.0;
        var gxy = 0.0;
        var gyy = 0.0;
        var n = 0u;
        for (var dy = -r; dy <= r; dy = dy + 1) {
            for (var dx = -r; dx <= r; dx = dx + 1) {
                let x = p.x + f32(dx);
                let y = p.y + f32(dy);
                let gx = 0.5 * (sample(from_frame, l, x + 1.0, y) - sample(from_frame, l, x - 1.0, y));
                let gy = 0.5 * (sample(from_frame, l, x, y + 1.0) - sample(from_frame, l, x, y - 1.0));
                window_i[n] = sample(from_frame, l, x, y);
                window_gx[n] = gx;
                window_gy[n] = gy;
                gxx = gxx + gx * gx;
                gxy = gxy + gx * gy;
                gyy = gyy + gy * gy;
                n = n + 1u;
            }
        }
        let det = gxx * gyy - gxy * gxy;
        var nu = vec2<f32>(0.0);
        if (det > 1e-6) {
            for (var k = 0u; k < params.iterations; k = k + 1u) {
                var bx = 0.0;
                var by = 0.0;
                var m = 0u;
                for (var dy = -r; dy <= r; dy = dy + 1) {
                    for (var dx = -r; dx <= r; dx = dx + 1) {
                        let x = p.x + f32(dx) + guess.x + nu.x;
                        let y = p.y + f32(dy) + guess.y + nu.y;
                        let diff = window_i[m] - sample(to_frame, l, x, y);
                        bx = bx + diff * window_gx[m];
                        by = by + diff * window_gy[m];
                        m = m + 1u;
                    }
                }
                let eta = vec2<f32>(gyy * bx - gxy * by, gxx * by - gxy * bx) / det;
                nu = nu + eta;
                if (length(eta) < params.epsilon) {
                    break;
                }
            }
        }
        if (l > 0u) {
            guess = 2.0 * (guess + nu);
        } else {
            flow = guess + nu;
            let trace = gxx + gyy;
            let root = sqrt((gxx - gyy) * (gxx - gyy) + 4.0 * gxy * gxy);
            min_eigen = 0.5 * (trace - root) / f32(n);
            var total = 0.0;
            var m = 0u;
            for (var dy = -r; dy <= r; dy = dy + 1) {
                for (var dx = -r; dx <= r; dx = dx + 1) {
                    let x = p.x + f32(dx) + flow.x;
                    let y = p.y + f32(dy) + flow.y;
                    total = total + abs(window_i[m] - sample(to_frame, 0u, x, y));
                    m = m + 1u;
                }
            }
            mean_residual = total / f32(n);
        }
    }

    let end = q + flow;
    let w0 = f32(params.level[0].width);
    let h0 = f32(params.level[0].height);
    let finite = flow.x == flow.x && flow.y == flow.y;
    let inside = end.x >= 0.0 && end.y >= 0.0 && end.x <= w0 - 1.0 && end.y <= h0 - 1.0;
    let ok = finite && inside && min_eigen > params.min_eigen && mean_residual < params.max_residual;
    displacement[2u * item] = select(0.0, flow.x, finite);
    displacement[2u * item + 1u] = select(0.0, flow.y, finite);
    visible[item] = select(0u, 1u, ok);
    residual[item] = mean_residual;
}
