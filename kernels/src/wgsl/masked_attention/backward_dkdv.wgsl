// dv[j] = Σ_i p_ij dout_i;  dk[j] = scale · Σ_i p_ij (dout_i · v_j − delta_i) q_i. One invocation per key row,
// query tiles (A = q, B = dout) loaded by tiles.wgsl; forbidden tiles are skipped. Loops as common.wgsl says.
@group(0) @binding(7) var<storage, read_write> dout: array<IO>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;
@group(0) @binding(9) var<storage, read_write> delta: array<f32>;
@group(0) @binding(10) var<storage, read_write> dk: array<IO>;
@group(0) @binding(11) var<storage, read_write> dv: array<IO>;

fn a_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_q(start, c4, DIM);
}

fn b_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_dout(start, c4, DIM);
}

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let kt = wid.x;
    let bh = wid.y;
    let base = bh * params.seq * DIM;
    let j = kt * TILE + lid;
    let valid = j < params.seq;
    let row = min(j, params.seq - 1u);
    let key_group = group_of[row];
    var krow: array<vec4<f32>, LANES>;
    var vrow: array<vec4<f32>, LANES>;
    var dk_acc: array<vec4<f32>, LANES>;
    var dv_acc: array<vec4<f32>, LANES>;
    for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
        krow[c4] = read4_k(base + row * DIM, c4, DIM) * params.scale;
        vrow[c4] = read4_v(base + row * DIM, c4, DIM);
        dk_acc[c4] = vec4<f32>(0.0);
        dv_acc[c4] = vec4<f32>(0.0);
    }
    for (var qt = 0u; qt < params.tiles; qt = qt + 1u) {
        let kind = tile_kind(qt, kt);
        if (kind == 0u) { continue; }
        open_tile(qt, lid, base);
        for (var ii = 0u; ii < TILE; ii = ii + 1u) {
            // The query's row statistics: one address for the whole workgroup (a broadcast read).
            let query = bh * params.seq + min(qt * TILE + ii, params.seq - 1u);
            var s4 = vec4<f32>(0.0);
            var dp4 = vec4<f32>(0.0);
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                s4 = s4 + tile_a_at(ii, c4) * krow[c4];
                dp4 = dp4 + tile_b_at(ii, c4) * vrow[c4];
            }
            let s = (s4.x + s4.y) + (s4.z + s4.w);
            let dp = (dp4.x + dp4.y) + (dp4.z + dp4.w);
            let p = select(0.0, exp(s - lse[query]), pair_allowed(kind, tile_group_at(ii), key_group));
            let ds = p * (dp - delta[query]);
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                dv_acc[c4] = dv_acc[c4] + p * tile_b_at(ii, c4);
                dk_acc[c4] = dk_acc[c4] + ds * tile_a_at(ii, c4);
            }
        }
        close_tile();
    }
    if (valid) {
        for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
            write4_dk(base + j * DIM, c4, DIM, dk_acc[c4] * params.scale);
            write4_dv(base + j * DIM, c4, DIM, dv_acc[c4]);
        }
    }
}
