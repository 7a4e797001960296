// Online-softmax forward: out = softmax(q kᵀ · scale | mask) v and the natural-log lse of each row. Workgroup
// (x, bh) owns query rows x · OWN … of one (batch, head), ROWS per invocation (tiles.wgsl), so each key or
// value element read from workgroup memory serves ROWS products. Key tiles (A = k, B = v) are loaded by
// tiles.wgsl, those of walk_first … walk_end only (a long walk is split over dispatches, the running softmax
// carried between them: tiles.wgsl); one is skipped when it meets none of the workgroup's rows. Loops as common.wgsl says (the row loops have compile-time trip counts
// too); masked pairs are excluded by select, not by branches, and get probability 0 exactly.
@group(0) @binding(7) var<storage, read_write> out: array<ROW>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;
// The running softmax of each own row between the dispatches of a split walk (tiles.wgsl):
// [BH][query spans · OWN rows][acc's LANES vec4s, then (m, l, 0, 0)]. A one-element dummy when there is
// one dispatch.
@group(0) @binding(9) var<storage, read_write> carry: array<vec4<f32>>;

const CARRY_STRIDE: u32 = LANES + 1u;

fn a_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_k(start, c4, DIM);
}

fn b_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_v(start, c4, DIM);
}

// Each row's TILE scores of the current key tile, between the max pass and the accumulate pass (each
// invocation its own slots, so no barrier). They live in workgroup memory rather than a private array: the
// token loop is not unrolled, so a private array indexed by it stays an array, and lavapipe (LLVM's
// coroutine frame building) then took 16 s to compile this kernel at D = 64 and 85 s at D = 128, against
// 1.5 s and 2.5 s this way, at the same run time. A masked pair is stored as NEG_INF, which no allowed
// score of finite inputs reaches.
var<workgroup> scores: array<f32, OWN * TILE>;

@compute @workgroup_size({{invocations}})
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    load_sizes();
    let scale = params.scale;
    let first = wid.x * OWN;
    let bh = wid.y;
    let base = bh * seq_len * DIM;
    var qrow: array<array<vec4<f32>, LANES>, ROWS>;
    var acc: array<array<vec4<f32>, LANES>, ROWS>;
    var row_group: array<u32, ROWS>;
    var m: array<f32, ROWS>;
    var l: array<f32, ROWS>;
    for (var r = 0u; r < ROWS; r = r + 1u) {
        let i = first + r * INVOCATIONS + lid;
        let row = min(i, seq_len - 1u);
        row_group[r] = group_or_sentinel(i);
        m[r] = NEG_INF;
        l[r] = 0.0;
        for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
            acc[r][c4] = vec4<f32>(0.0);
            qrow[r][c4] = read4_q(base + row * DIM, c4, DIM) * scale;
        }
    }
    let own_rows = (seq_len + OWN - 1u) / OWN * OWN;
    let carried = (bh * own_rows + first) * CARRY_STRIDE;
    if (resuming()) {
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let at = carried + (r * INVOCATIONS + lid) * CARRY_STRIDE;
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { acc[r][c4] = carry[at + c4]; }
            let state = carry[at + LANES];
            m[r] = state.x;
            l[r] = state.y;
        }
    }
    var half = 0u;
    for (var kt = walk_first; kt < walk_end; kt = kt + 1u) {
        if (span_kind(first, kt, true) == 0u) { continue; }
        var kind: array<u32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) { kind[r] = row_tile_kind(first + r * INVOCATIONS + lid, kt, true); }
        open_tile(kt, lid, base, half);
        var tile_max: array<f32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) { tile_max[r] = NEG_INF; }
        for (var jj = 0u; jj < TILE; jj = jj + 1u) {
            var dot4: array<vec4<f32>, ROWS>;
            for (var r = 0u; r < ROWS; r = r + 1u) { dot4[r] = vec4<f32>(0.0); }
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                let key = tile_a_at(half, jj, c4);
                for (var r = 0u; r < ROWS; r = r + 1u) { dot4[r] = dot4[r] + qrow[r][c4] * key; }
            }
            let key_group = tile_group_at(half, jj);
            for (var r = 0u; r < ROWS; r = r + 1u) {
                let ok = pair_allowed(kind[r], row_group[r], key_group);
                let score = select(NEG_INF, (dot4[r].x + dot4[r].y) + (dot4[r].z + dot4[r].w), ok);
                scores[(r * INVOCATIONS + lid) * TILE + jj] = score;
                tile_max[r] = max(tile_max[r], score);
            }
        }
        var m_new: array<f32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) {
            m_new[r] = max(m[r], tile_max[r]);
            let correction = exp(m[r] - m_new[r]);
            l[r] = l[r] * correction;
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { acc[r][c4] = acc[r][c4] * correction; }
        }
        for (var jj = 0u; jj < TILE; jj = jj + 1u) {
            var p: array<f32, ROWS>;
            for (var r = 0u; r < ROWS; r = r + 1u) {
                let score = scores[(r * INVOCATIONS + lid) * TILE + jj];
                p[r] = select(0.0, exp(score - m_new[r]), score > NEG_INF);
                l[r] = l[r] + p[r];
            }
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                let value = tile_b_at(half, jj, c4);
                for (var r = 0u; r < ROWS; r = r + 1u) { acc[r][c4] = acc[r][c4] + p[r] * value; }
            }
        }
        for (var r = 0u; r < ROWS; r = r + 1u) { m[r] = m_new[r]; }
        half = next_half(half);
    }
    if (!finishing()) {
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let at = carried + (r * INVOCATIONS + lid) * CARRY_STRIDE;
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { carry[at + c4] = acc[r][c4]; }
            carry[at + LANES] = vec4<f32>(m[r], l[r], 0.0, 0.0);
        }
        return;
    }
    for (var r = 0u; r < ROWS; r = r + 1u) {
        let i = first + r * INVOCATIONS + lid;
        if (i < seq_len) {
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) { write4_out(base + i * DIM, c4, DIM, acc[r][c4] / l[r]); }
            lse[bh * seq_len + i] = m[r] + log(l[r]);
        }
    }
}
