// Online-softmax forward: out = softmax(q kᵀ · scale | mask) v and the natural-log lse of each row. One
// invocation per query row, key tiles (A = k, B = v) loaded by tiles.wgsl. Loops as common.wgsl says; masked
// pairs are excluded by select, not by branches, and get probability 0 exactly.
@group(0) @binding(7) var<storage, read_write> out: array<IO>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;

fn a_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_k(start, c4, DIM);
}

fn b_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_v(start, c4, DIM);
}

// Each invocation's TILE scores of the current key tile, between the max pass and the accumulate pass (its
// own slots only, so no barrier). They live in workgroup memory rather than a private array: the token loop
// is not unrolled, so a private array indexed by it stays an array, and lavapipe (LLVM's coroutine frame
// building) then took 16 s to compile this kernel at D = 64 and 85 s at D = 128, against 1.5 s and 2.5 s
// this way, at the same run time. A masked pair is stored as NEG_INF, which no allowed score of finite
// inputs reaches.
var<workgroup> scores: array<f32, TILE * TILE>;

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
    var acc: array<vec4<f32>, LANES>;
    for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
        acc[c4] = vec4<f32>(0.0);
        qrow[c4] = read4_q(base + row * DIM, c4, DIM) * params.scale;
    }
    var m = NEG_INF;
    var l = 0.0;
    for (var kt = 0u; kt < params.tiles; kt = kt + 1u) {
        let kind = tile_kind(qt, kt);
        if (kind == 0u) { continue; }
        open_tile(kt, lid, base);
        var tile_max = NEG_INF;
        for (var jj = 0u; jj < TILE; jj = jj + 1u) {
            var dot4 = vec4<f32>(0.0);
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { dot4 = dot4 + qrow[c4] * tile_a_at(jj, c4); }
            let ok = pair_allowed(kind, row_group, tile_group_at(jj));
            let score = select(NEG_INF, (dot4.x + dot4.y) + (dot4.z + dot4.w), ok);
            scores[lid * TILE + jj] = score;
            tile_max = max(tile_max, score);
        }
        let m_new = max(m, tile_max);
        let correction = exp(m - m_new);
        l = l * correction;
        for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { acc[c4] = acc[c4] * correction; }
        for (var jj = 0u; jj < TILE; jj = jj + 1u) {
            let score = scores[lid * TILE + jj];
            let p = select(0.0, exp(score - m_new), score > NEG_INF);
            l = l + p;
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { acc[c4] = acc[c4] + p * tile_b_at(jj, c4); }
        }
        m = m_new;
        close_tile();
    }
    if (valid) {
        for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { write4_out(base + i * DIM, c4, DIM, acc[c4] / l); }
        lse[bh * params.seq + i] = m + log(l);
    }
}
