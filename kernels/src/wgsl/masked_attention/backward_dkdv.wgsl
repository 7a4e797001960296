// dv[j] = Σ_i p_ij dout_i;  dk[j] = scale · Σ_i p_ij (dout_i · v_j − delta_i) q_i. One invocation per key row,
// query tiles streamed through workgroup memory; forbidden tiles are skipped.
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
@group(0) @binding(10) var<storage, read_write> dk: array<f32>;
@group(0) @binding(11) var<storage, read_write> dv: array<f32>;

var<workgroup> tile_rows: array<f32, 32>;  // lse and delta of the 16 query rows

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let kt = wid.x;
    let bh = wid.y;
    let d = params.dim;
    let base = bh * params.seq * d;
    let j = kt * TILE + lid;
    let valid = j < params.seq;
    let row = min(j, params.seq - 1u);
    var krow: array<f32, MAX_D>;
    var vrow: array<f32, MAX_D>;
    var dk_acc: array<f32, MAX_D>;
    var dv_acc: array<f32, MAX_D>;
    for (var c = 0u; c < d; c = c + 1u) {
        krow[c] = k[base + row * d + c];
        vrow[c] = v[base + row * d + c];
        dk_acc[c] = 0.0;
        dv_acc[c] = 0.0;
    }
    for (var qt = 0u; qt < params.tiles; qt = qt + 1u) {
        let kind = tile_kind(qt, kt, lid);
        if (kind == 0u) { continue; }
        let i_load = qt * TILE + lid;
        for (var c = 0u; c < d; c = c + 1u) {
            var qv = 0.0;
            var dv_in = 0.0;
            if (i_load < params.seq) {
                qv = q[base + i_load * d + c];
                dv_in = dout[base + i_load * d + c];
            }
            tile_a[lid * MAX_D + c] = qv;
            tile_b[lid * MAX_D + c] = dv_in;
        }
        let r = min(i_load, params.seq - 1u);
        tile_rows[lid] = lse[bh * params.seq + r];
        tile_rows[16u + lid] = delta[bh * params.seq + r];
        workgroupBarrier();
        if (valid) {
            for (var ii = 0u; ii < TILE; ii = ii + 1u) {
                let i = qt * TILE + ii;
                if (i < params.seq && (kind == 1u || pair_allowed(i, j))) {
                    var s = 0.0;
                    var dp = 0.0;
                    for (var c = 0u; c < d; c = c + 1u) {
                        s = s + tile_a[ii * MAX_D + c] * krow[c];
                        dp = dp + tile_b[ii * MAX_D + c] * vrow[c];
                    }
                    let p = exp(s * params.scale - tile_rows[ii]);
                    let ds = p * (dp - tile_rows[16u + ii]);
                    for (var c = 0u; c < d; c = c + 1u) {
                        dv_acc[c] = dv_acc[c] + p * tile_b[ii * MAX_D + c];
                        dk_acc[c] = dk_acc[c] + ds * tile_a[ii * MAX_D + c];
                    }
                }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var c = 0u; c < d; c = c + 1u) {
            dk[base + j * d + c] = dk_acc[c] * params.scale;
            dv[base + j * d + c] = dv_acc[c];
        }
    }
}
