// dq[i] = scale · Σ_j p_ij (dout_i · v_j − delta_i) k_j, scores recomputed tile by tile from q, k and lse.
// One invocation per query row, key tiles (A = k, B = v) loaded by tiles.wgsl (loops as common.wgsl says).
@group(0) @binding(7) var<storage, read_write> dout: array<IO>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;
@group(0) @binding(9) var<storage, read_write> delta: array<f32>;
@group(0) @binding(10) var<storage, read_write> dq: array<IO>;

fn a_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_k(start, c4, DIM);
}

fn b_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_v(start, c4, DIM);
}

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let qt = wid.x;
    let bh = wid.y;
    let base = bh * params.seq * DIM;
    let i = qt * TILE + lid;
    let valid = i < params.seq;
    let row = min(i, params.seq - 1u);
    let row_group = group_of[row];
    var qrow: array<vec4<f32>, LANES>;
    var drow: array<vec4<f32>, LANES>;
    var acc: array<vec4<f32>, LANES>;
    for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
        qrow[c4] = read4_q(base + row * DIM, c4, DIM) * params.scale;
        drow[c4] = read4_dout(base + row * DIM, c4, DIM);
        acc[c4] = vec4<f32>(0.0);
    }
    let row_lse = lse[bh * params.seq + row];
    let row_delta = delta[bh * params.seq + row];
    for (var kt = 0u; kt < params.tiles; kt = kt + 1u) {
        let kind = tile_kind(qt, kt);
        if (kind == 0u) { continue; }
        open_tile(kt, lid, base);
        for (var jj = 0u; jj < TILE; jj = jj + 1u) {
            var s4 = vec4<f32>(0.0);
            var dp4 = vec4<f32>(0.0);
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                s4 = s4 + qrow[c4] * tile_a_at(jj, c4);
                dp4 = dp4 + drow[c4] * tile_b_at(jj, c4);
            }
            let s = (s4.x + s4.y) + (s4.z + s4.w);
            let dp = (dp4.x + dp4.y) + (dp4.z + dp4.w);
            let p = select(0.0, exp(s - row_lse), pair_allowed(kind, row_group, tile_group_at(jj)));
            let ds = p * (dp - row_delta);
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { acc[c4] = acc[c4] + ds * tile_a_at(jj, c4); }
        }
        close_tile();
    }
    if (valid) {
        for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { write4_dq(base + i * DIM, c4, DIM, acc[c4] * params.scale); }
    }
}
