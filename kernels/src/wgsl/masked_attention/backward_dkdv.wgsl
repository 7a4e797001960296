// dv[j] = Σ_i p_ij dout_i;  dk[j] = scale · Σ_i p_ij (dout_i · v_j − delta_i) q_i. One invocation per key row,
// query tiles streamed through workgroup memory; forbidden tiles are skipped.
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
    let d4 = (d + 3u) / 4u;
    let base = bh * params.seq * d;
    let j = kt * TILE + lid;
    let valid = j < params.seq;
    let row = min(j, params.seq - 1u);
    var krow: array<vec4<f32>, LANES>;
    var vrow: array<vec4<f32>, LANES>;
    var dk_acc: array<vec4<f32>, LANES>;
    var dv_acc: array<vec4<f32>, LANES>;
    for (var c4 = 0u; c4 < d4; c4 = c4 + 1u) {
        krow[c4] = read4_k(base + row * d, c4, d);
        vrow[c4] = read4_v(base + row * d, c4, d);
        dk_acc[c4] = vec4<f32>(0.0);
        dv_acc[c4] = vec4<f32>(0.0);
    }
    for (var qt = 0u; qt < params.tiles; qt = qt + 1u) {
        let kind = tile_kind(qt, kt, lid);
        if (kind == 0u) { continue; }
        let i_load = qt * TILE + lid;
        for (var c4 = 0u; c4 < d4; c4 = c4 + 1u) {
            var qv = vec4<f32>(0.0);
            var gv = vec4<f32>(0.0);
            if (i_load < params.seq) {
                qv = read4_q(base + i_load * d, c4, d);
                gv = read4_dout(base + i_load * d, c4, d);
            }
            tile_a[lid * MAX_D4 + c4] = qv;
            tile_b[lid * MAX_D4 + c4] = gv;
        }
        let r = min(i_load, params.seq - 1u);
        tile_rows[lid] = lse[bh * params.seq + r];
        tile_rows[16u + lid] = delta[bh * params.seq + r];
        workgroupBarrier();
        if (valid) {
            for (var ii = 0u; ii < TILE; ii = ii + 1u) {
                let i = qt * TILE + ii;
                if (i < params.seq && (kind == 1u || pair_allowed(i, j))) {
                    var s4 = vec4<f32>(0.0);
                    var dp4 = vec4<f32>(0.0);
                    for (var c4 = 0u; c4 < d4; c4 = c4 + 1u) {
                        s4 = s4 + tile_a[ii * MAX_D4 + c4] * krow[c4];
                        dp4 = dp4 + tile_b[ii * MAX_D4 + c4] * vrow[c4];
                    }
                    let s = s4.x + s4.y + s4.z + s4.w;
                    let dp = dp4.x + dp4.y + dp4.z + dp4.w;
                    let p = exp(s * params.scale - tile_rows[ii]);
                    let ds = p * (dp - tile_rows[16u + ii]);
                    for (var c4 = 0u; c4 < d4; c4 = c4 + 1u) {
                        dv_acc[c4] = dv_acc[c4] + p * tile_b[ii * MAX_D4 + c4];
                        dk_acc[c4] = dk_acc[c4] + ds * tile_a[ii * MAX_D4 + c4];
                    }
                }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var c4 = 0u; c4 < d4; c4 = c4 + 1u) {
            write4_dk(base + j * d, c4, d, dk_acc[c4] * params.scale);
            write4_dv(base + j * d, c4, d, dv_acc[c4]);
        }
    }
}
