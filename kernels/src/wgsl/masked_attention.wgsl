// Fused masked attention, forward and backward, for token-group masks.
//
// q, k, v, out, dout: [BH, S, D] f32 (BH = batch × heads), lse and delta: [BH, S].
// A token's group is group_of[token]; query i may attend to key j when allowed[g(i) * G + g(j)] != 0.
// tile_class[qt * tiles + kt] classifies each 16 × 16 tile of the score matrix on the host:
// 0 = no allowed pair (skipped: neither loaded nor computed), 1 = all pairs allowed (no per-element test),
// 2 = mixed (per-element test). One workgroup handles 16 rows of one (batch, head); one invocation one row.

const TILE: u32 = 16u;
const MAX_D: u32 = 128u;
const NEG_INF: f32 = -3.0e38;

struct Params {
    seq: u32,
    dim: u32,
    tiles: u32,
    groups: u32,
    scale: f32,
    rows: u32,        // BH * S, for the delta kernel
    row_items: u32,   // dispatch stride of the delta kernel
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> group_of: array<u32>;
@group(0) @binding(5) var<storage, read> allowed: array<u32>;
@group(0) @binding(6) var<storage, read> tile_class: array<u32>;
@group(0) @binding(7) var<storage, read> dout: array<f32>;       // backward only (forward: unused dummy)
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;  // written by forward, read by backward
@group(0) @binding(9) var<storage, read_write> delta: array<f32>;
@group(0) @binding(10) var<storage, read_write> out_a: array<f32>; // forward: out;  dq kernel: dq;  dkdv: dk
@group(0) @binding(11) var<storage, read_write> out_b: array<f32>; // delta kernel reads out here;  dkdv: dv

var<workgroup> tile_a: array<f32, 2048>;   // 16 rows × MAX_D
var<workgroup> tile_b: array<f32, 2048>;
var<workgroup> tile_rows: array<f32, 32>;  // dkdv: lse and delta of the 16 query rows
var<workgroup> class_shared: u32;

fn pair_allowed(i: u32, j: u32) -> bool {
    return allowed[group_of[i] * params.groups + group_of[j]] != 0u;
}

// Loads row `row` of `src` (if < seq) into row `lid` of a shared tile; zero beyond.
fn load_rows(lid: u32, base: u32, row: u32, which: u32) {
    let d = params.dim;
    for (var c = 0u; c < d; c = c + 1u) {
        var value = 0.0;
        if (row < params.seq) {
            if (which == 0u) { value = k[base + row * d + c]; }
            else if (which == 1u) { value = v[base + row * d + c]; }
            else if (which == 2u) { value = q[base + row * d + c]; }
            else { value = dout[base + row * d + c]; }
        }
        if (which == 0u || which == 2u) { tile_a[lid * MAX_D + c] = value; } else { tile_b[lid * MAX_D + c] = value; }
    }
}

@compute @workgroup_size(16)
fn forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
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
        if (lid == 0u) { class_shared = tile_class[qt * params.tiles + kt]; }
        let kind = workgroupUniformLoad(&class_shared);
        if (kind == 0u) { continue; }
        load_rows(lid, base, kt * TILE + lid, 0u);
        load_rows(lid, base, kt * TILE + lid, 1u);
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
        for (var c = 0u; c < d; c = c + 1u) { out_a[base + i * d + c] = acc[c] / l; }
        lse[bh * params.seq + i] = m + log(l);
    }
}

// delta[row] = dout[row] · out[row]
@compute @workgroup_size(64)
fn row_delta(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * params.row_items;
    if (row >= params.rows) { return; }
    var sum = 0.0;
    for (var c = 0u; c < params.dim; c = c + 1u) {
        sum = sum + dout[row * params.dim + c] * out_b[row * params.dim + c];
    }
    delta[row] = sum;
}

// dq[i] = scale · Σ_j p_ij (dout_i · v_j − delta_i) k_j
@compute @workgroup_size(16)
fn backward_dq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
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
        if (lid == 0u) { class_shared = tile_class[qt * params.tiles + kt]; }
        let kind = workgroupUniformLoad(&class_shared);
        if (kind == 0u) { continue; }
        load_rows(lid, base, kt * TILE + lid, 0u);
        load_rows(lid, base, kt * TILE + lid, 1u);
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
        for (var c = 0u; c < d; c = c + 1u) { out_a[base + i * d + c] = acc[c] * params.scale; }
    }
}

// dv[j] = Σ_i p_ij dout_i;  dk[j] = scale · Σ_i p_ij (dout_i · v_j − delta_i) q_i
@compute @workgroup_size(16)
fn backward_dkdv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let kt = wid.x;
    let bh = wid.y;
    let d = params.dim;
    let base = bh * params.seq * d;
    let j = kt * TILE + lid;
    let valid = j < params.seq;
    let row = min(j, params.seq - 1u);
    var krow: array<f32, MAX_D>;
    var vrow: array<f32, MAX_D>;
    var dk: array<f32, MAX_D>;
    var dv: array<f32, MAX_D>;
    for (var c = 0u; c < d; c = c + 1u) {
        krow[c] = k[base + row * d + c];
        vrow[c] = v[base + row * d + c];
        dk[c] = 0.0;
        dv[c] = 0.0;
    }
    for (var qt = 0u; qt < params.tiles; qt = qt + 1u) {
        if (lid == 0u) { class_shared = tile_class[qt * params.tiles + kt]; }
        let kind = workgroupUniformLoad(&class_shared);
        if (kind == 0u) { continue; }
        let i_load = qt * TILE + lid;
        load_rows(lid, base, i_load, 2u);
        load_rows(lid, base, i_load, 3u);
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
                        dv[c] = dv[c] + p * tile_b[ii * MAX_D + c];
                        dk[c] = dk[c] + ds * tile_a[ii * MAX_D + c];
                    }
                }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var c = 0u; c < d; c = c + 1u) {
            out_a[base + j * d + c] = dk[c] * params.scale;
            out_b[base + j * d + c] = dv[c];
        }
    }
}
