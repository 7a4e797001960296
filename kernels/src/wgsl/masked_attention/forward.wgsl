// Online-softmax forward: out = softmax(q kᵀ · scale | mask) v and the natural-log lse of each row.
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> q: array<f32>;
@group(0) @binding(2) var<storage, read_write> k: array<f32>;
@group(0) @binding(3) var<storage, read_write> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> group_of: array<u32>;
@group(0) @binding(5) var<storage, read_write> allowed: array<u32>;
@group(0) @binding(6) var<storage, read_write> tile_class: array<u32>;
@group(0) @binding(7) var<storage, read_write> out: array<f32>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let qt = wid.x;
    let bh = wid.y;
    let d = params.dim;
    let base = bh * params.seq * d;
    let i = qt * TILE + lid;
    let valid = i < params.seq;
    var qrow: array<f32, MAX_D>;
    var acc: array<f32, MAX_D>;
    for (var c = 0u; c < d; c = c + 1u) {
        acc[c] = 0.0;
        qrow[c] = select(0.0, q[base + min(i, params.seq - 1u) * d + c], valid);
    }
    var m = NEG_INF;
    var l = 0.0;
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
            var s: array<f32, 16>;
            var tile_max = NEG_INF;
            for (var jj = 0u; jj < TILE; jj = jj + 1u) {
                let j = kt * TILE + jj;
                s[jj] = NEG_INF;
                if (j < params.seq && (kind == 1u || pair_allowed(i, j))) {
                    var dot = 0.0;
                    for (var c = 0u; c < d; c = c + 1u) { dot = dot + qrow[c] * tile_a[jj * MAX_D + c]; }
                    s[jj] = dot * params.scale;
                    tile_max = max(tile_max, s[jj]);
                }
            }
            if (tile_max > NEG_INF) {
                let m_new = max(m, tile_max);
                let correction = exp(m - m_new);
                l = l * correction;
                for (var c = 0u; c < d; c = c + 1u) { acc[c] = acc[c] * correction; }
                for (var jj = 0u; jj < TILE; jj = jj + 1u) {
                    if (s[jj] > NEG_INF) {
                        let p = exp(s[jj] - m_new);
                        l = l + p;
                        for (var c = 0u; c < d; c = c + 1u) { acc[c] = acc[c] + p * tile_b[jj * MAX_D + c]; }
                    }
                }
                m = m_new;
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var c = 0u; c < d; c = c + 1u) { out[base + i * d + c] = acc[c] / l; }
        lse[bh * params.seq + i] = m + log(l);
    }
}
