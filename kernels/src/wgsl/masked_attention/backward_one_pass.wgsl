// All three gradients in one pass over the score tiles: each tile's scores and softmax gradient are computed
// once, not once for dq and again for dk/dv (5 products of 16 × 16 × D per tile instead of 7).
//   dv[j] = Σ_i p_ij dout_i;  dk[j] = scale · Σ_i ds_ij q_i;  dq[i] = scale · Σ_j ds_ij k_j,
//   ds_ij = p_ij (dout_i · v_j − delta_i).
// Workgroup (chunk, bh) takes the key tiles chunk, chunk + chunks, …; one invocation per key row holds its
// k, v and dk/dv sums in registers while the query tiles (A = q, B = dout) stream through tiles.wgsl. Each
// tile's ds goes to workgroup memory, where invocation ii then sums row ii's dq contribution over the
// tile's keys into the chunk's own f32 partial (dq_partial[chunk]): a read-modify-write by one invocation
// of one workgroup, in tile order, so the result does not depend on scheduling. backward_dq_sum.wgsl adds
// the chunks' partials in chunk order. Forbidden tiles are skipped; loops as common.wgsl says.
@group(0) @binding(7) var<storage, read_write> dout: array<IO>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;
@group(0) @binding(9) var<storage, read_write> delta: array<f32>;
@group(0) @binding(10) var<storage, read_write> dk: array<IO>;
@group(0) @binding(11) var<storage, read_write> dv: array<IO>;
@group(0) @binding(12) var<storage, read_write> dq_partial: array<f32>;

fn a_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_q(start, c4, DIM);
}

fn b_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_dout(start, c4, DIM);
}

// The current key tile's k rows (unscaled, zero past S) for the dq sums, and the tile's ds, [query][key].
var<workgroup> own_keys: array<vec4<f32>, {{tile_vec4s}}>;
var<workgroup> ds_tile: array<f32, TILE * TILE>;

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let chunk = wid.x;
    let bh = wid.y;
    let base = bh * params.seq * DIM;
    let partial = (chunk * params.rows + bh * params.seq) * DIM;
    // Rows lid, lid + TILE, …: the rows this invocation will add to (query ii = lid of every tile).
    for (var r = lid; r < params.seq; r = r + TILE) {
        for (var c = 0u; c < DIM; c = c + 1u) { dq_partial[partial + r * DIM + c] = 0.0; }
    }
    for (var kt = chunk; kt < params.tiles; kt = kt + params.chunks) {
        let j = kt * TILE + lid;
        let valid = j < params.seq;
        let row = min(j, params.seq - 1u);
        let key_group = group_or_sentinel(j);
        var krow: array<vec4<f32>, LANES>;
        var vrow: array<vec4<f32>, LANES>;
        var dk_acc: array<vec4<f32>, LANES>;
        var dv_acc: array<vec4<f32>, LANES>;
        for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
            let key = select(vec4<f32>(0.0), read4_k(base + row * DIM, c4, DIM), valid);
            own_keys[lid * LANES + c4] = key;
            krow[c4] = key * params.scale;
            vrow[c4] = read4_v(base + row * DIM, c4, DIM);
            dk_acc[c4] = vec4<f32>(0.0);
            dv_acc[c4] = vec4<f32>(0.0);
        }
        for (var qt = 0u; qt < params.tiles; qt = qt + 1u) {
            let kind = tile_kind(qt, kt);
            if (kind == 0u) { continue; }
            // Its barrier also publishes own_keys (written before the first tile, or after the last
            // tile's close_tile of the previous key tile).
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
                ds_tile[ii * TILE + lid] = ds;
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                    dv_acc[c4] = dv_acc[c4] + p * tile_b_at(ii, c4);
                    dk_acc[c4] = dk_acc[c4] + ds * tile_a_at(ii, c4);
                }
            }
            workgroupBarrier();
            var dq_acc: array<vec4<f32>, LANES>;
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { dq_acc[c4] = vec4<f32>(0.0); }
            for (var jj = 0u; jj < TILE; jj = jj + 1u) {
                let ds = ds_tile[lid * TILE + jj];
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { dq_acc[c4] = dq_acc[c4] + ds * own_keys[jj * LANES + c4]; }
            }
            let i = qt * TILE + lid;
            if (i < params.seq) {
                let at = partial + i * DIM;
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                    for (var e = 0u; e < 4u; e = e + 1u) {
                        let c = c4 * 4u + e;
                        if (c < DIM) { dq_partial[at + c] = dq_partial[at + c] + dq_acc[c4][e]; }
                    }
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
}
