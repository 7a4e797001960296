// dq[i] = scale · Σ_j p_ij (dout_i · v_j − delta_i) k_j, scores recomputed tile by tile from q, k and lse.
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> q: array<f32>;
@group(0) @binding(2) var<storage, read_write> k: array<f32>;
@group(0) @binding(3) var<storage, read_write> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> group_of: array<u32>;
@group(0) @binding(5) var<storage, read_write> allowed: array<u32>;
@group(0) @binding(6) var<storage, read_write> tile_class: array<u32>;
@group(0) @binding(7) var<storage, read_write> dout: array<f32>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;
@group(0) @binding(9) var<storage, read_write> delta: array<f32>;
@group(0) @binding(10) var<storage, read_write> dq: array<f32>;

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let qt = wid.x;
    let bh = wid.y;
    let d = params.dim;
    let base = bh * params.seq * d;
    let i = qt * TILE + lid;
    let valid = i < params.seq;
    let row = min(i, params.seq - 1u);
    var qrow: array<f32, MAX_D>;
    var drow: array<f32, MAX_D>;
    var acc: array<f32, MAX_D>;
    for (var c = 0u; c < d; c = c + 1u) {
        qrow[c] = q[base + row * d + c];
        drow[c] = dout[base + row * d + c];
        acc[c] = 0.0;
    }
    let row_lse = lse[bh * params.seq + row];
    let row_delta = delta[bh * params.seq + row];
    for (var kt = 0u; kt < params.tiles; kt = kt + 1u) {
        let kind = tile_kind(qt, kt, lid);
        if (kind == 0u) { continue; }
        let key = kt * TILE + lid;
        for (var c = 0u; c < d; c = c + 1u) {
            var kv = 0.0;
            var vv = 0.0;
            if (key < params.seq) {
                kv = k[base + key * d + c];
                vv = v[base + key * d + c];
            }
            tile_a[lid * MAX_D + c] = kv;
            tile_b[lid * MAX_D + c] = vv;
        }
        workgroupBarrier();
        if (valid) {
            for (var jj = 0u; jj < TILE; jj = jj + 1u) {
                let j = kt * TILE + jj;
                if (j < params.seq && (kind == 1u || pair_allowed(i, j))) {
                    var s = 0.0;
                    var dp = 0.0;
                    for (var c = 0u; c < d; c = c + 1u) {
                        s = s + qrow[c] * tile_a[jj * MAX_D + c];
                        dp = dp + drow[c] * tile_b[jj * MAX_D + c];
                    }
                    let p = exp(s * params.scale - row_lse);
                    let ds = p * (dp - row_delta);
                    for (var c = 0u; c < d; c = c + 1u) { acc[c] = acc[c] + ds * tile_a[jj * MAX_D + c]; }
                }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var c = 0u; c < d; c = c + 1u) { dq[base + i * d + c] = acc[c] * params.scale; }
    }
}
