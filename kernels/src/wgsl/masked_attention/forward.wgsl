// Online-softmax forward: out = softmax(q kᵀ · scale | mask) v and the natural-log lse of each row. Workgroup
// (x, bh) owns query rows x · OWN … of one (batch, head), ROWS per invocation or per group of PARTS
// invocations sharing their head dimension (tiles.wgsl), so each key or value element read from workgroup
// memory serves ROWS products. Key tiles (A = k, B = v) are loaded by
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

// Each row's TILE scores of the current key tile, between the max pass and the accumulate pass, one copy per
// part (`score_at`: each invocation its own slots, so no barrier). They live in workgroup memory rather than
// a private array: the token loop is not unrolled, so a private array indexed by it stays an array, and
// lavapipe (LLVM's coroutine frame building) then took 16 s to compile this kernel at D = 64 and 85 s at
// D = 128, against 1.5 s and 2.5 s this way, at the same run time. A masked pair is stored as NEG_INF, which
// no allowed score of finite inputs reaches. When a group's parts add their partial dots through workgroup
// memory (PARTS > 1 without subgroups), these slots hold the partials instead, and every part adds its
// group's after a barrier, each time it needs a score (`group_score`).
var<workgroup> scores: array<f32, ROWS * INVOCATIONS * TILE>;

const PARTIALS_IN_WORKGROUP: bool = PARTS > 1u && !SUBGROUP_REDUCE;

fn score_at(r: u32, member: u32, jj: u32) -> u32 {
    return ((own_slot(r) * PARTS) + member) * TILE + jj;
}

// Own row r's score at the tile's key jj from its group's partials (PARTIALS_IN_WORKGROUP), masked.
fn group_score(r: u32, jj: u32, ok: bool) -> f32 {
    var partials: array<f32, PARTS>;
    for (var p = 0u; p < PARTS; p = p + 1u) { partials[p] = scores[score_at(r, p, jj)]; }
    return select(NEG_INF, pairwise_sum(partials), ok);
}

@compute @workgroup_size({{invocations}})
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    load_sizes();
    take_place(lid);
    let scale = params.scale;
    let first = wid.x * OWN;
    let bh = wid.y;
    let base = bh * seq_len * DIM;
    var qrow: array<array<vec4<f32>, PART_LANES>, ROWS>;
    var acc: array<array<vec4<f32>, PART_LANES>, ROWS>;
    var row_group: array<u32, ROWS>;
    var m: array<f32, ROWS>;
    var l: array<f32, ROWS>;
    for (var r = 0u; r < ROWS; r = r + 1u) {
        let i = first + own_slot(r);
        let row = min(i, seq_len - 1u);
        row_group[r] = group_or_sentinel(i);
        m[r] = NEG_INF;
        l[r] = 0.0;
        for (var c = 0u; c < PART_LANES; c = c + 1u) {
            let c4 = part_lane(c);
            acc[r][c] = vec4<f32>(0.0);
            let q4 = read4_q(base + row * DIM, min(c4, LANES - 1u), DIM);
            qrow[r][c] = select(vec4<f32>(0.0), q4, c4 < LANES) * scale;
        }
    }
    let own_rows = (seq_len + OWN - 1u) / OWN * OWN;
    let carried = (bh * own_rows + first) * CARRY_STRIDE;
    if (resuming()) {
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let at = carried + own_slot(r) * CARRY_STRIDE;
            for (var c = 0u; c < PART_LANES; c = c + 1u) {
                let c4 = part_lane(c);
                acc[r][c] = select(vec4<f32>(0.0), carry[at + min(c4, LANES - 1u)], c4 < LANES);
            }
            let state = carry[at + LANES];
            m[r] = state.x;
            l[r] = state.y;
        }
    }
    var half = 0u;
    for (var kt = walk_first; kt < walk_end; kt = kt + 1u) {
        if (span_kind(first, kt, true) == 0u) { continue; }
        var kind: array<u32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) { kind[r] = row_tile_kind(first + own_slot(r), kt, true); }
        open_tile(kt, lid, base, half);
        var tile_max: array<f32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) { tile_max[r] = NEG_INF; }
        for (var jj = 0u; jj < TILE; jj = jj + 1u) {
            var dot4: array<vec4<f32>, ROWS>;
            for (var r = 0u; r < ROWS; r = r + 1u) { dot4[r] = vec4<f32>(0.0); }
            let keys = staged_a(half, jj);
            for (var c = 0u; c < PART_LANES; c = c + 1u) {
                for (var r = 0u; r < ROWS; r = r + 1u) { dot4[r] = dot4[r] + qrow[r][c] * keys[c]; }
            }
            let key_group = tile_group_at(half, jj);
            for (var r = 0u; r < ROWS; r = r + 1u) {
                let dot = across_parts((dot4[r].x + dot4[r].y) + (dot4[r].z + dot4[r].w));
                let ok = pair_allowed(kind[r], row_group[r], key_group);
                let score = select(NEG_INF, dot, ok);
                scores[score_at(r, part, jj)] = select(score, dot, PARTIALS_IN_WORKGROUP);
                tile_max[r] = max(tile_max[r], score);
            }
        }
        if (PARTIALS_IN_WORKGROUP) {
            // Every part's partials are in; the maxima above were of partials.
            workgroupBarrier();
            for (var r = 0u; r < ROWS; r = r + 1u) { tile_max[r] = NEG_INF; }
            for (var jj = 0u; jj < TILE; jj = jj + 1u) {
                let key_group = tile_group_at(half, jj);
                for (var r = 0u; r < ROWS; r = r + 1u) {
                    let ok = pair_allowed(kind[r], row_group[r], key_group);
                    tile_max[r] = max(tile_max[r], group_score(r, jj, ok));
                }
            }
        }
        var m_new: array<f32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) {
            m_new[r] = max(m[r], tile_max[r]);
            let correction = exp(m[r] - m_new[r]);
            l[r] = l[r] * correction;
            for (var c = 0u; c < PART_LANES; c = c + 1u) { acc[r][c] = acc[r][c] * correction; }
        }
        for (var jj = 0u; jj < TILE; jj = jj + 1u) {
            let key_group = tile_group_at(half, jj);
            var p: array<f32, ROWS>;
            for (var r = 0u; r < ROWS; r = r + 1u) {
                var score = scores[score_at(r, part, jj)];
                if (PARTIALS_IN_WORKGROUP) {
                    score = group_score(r, jj, pair_allowed(kind[r], row_group[r], key_group));
                }
                p[r] = select(0.0, exp(score - m_new[r]), score > NEG_INF);
                l[r] = l[r] + p[r];
            }
            let values = staged_b(half, jj);
            for (var c = 0u; c < PART_LANES; c = c + 1u) {
                for (var r = 0u; r < ROWS; r = r + 1u) { acc[r][c] = acc[r][c] + p[r] * values[c]; }
            }
        }
        for (var r = 0u; r < ROWS; r = r + 1u) { m[r] = m_new[r]; }
        half = next_half(half);
    }
    if (!finishing()) {
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let at = carried + own_slot(r) * CARRY_STRIDE;
            for (var c = 0u; c < PART_LANES; c = c + 1u) {
                let c4 = part_lane(c);
                if (c4 < LANES) { carry[at + c4] = acc[r][c]; }
            }
            if (part == 0u) { carry[at + LANES] = vec4<f32>(m[r], l[r], 0.0, 0.0); }
        }
        return;
    }
    for (var r = 0u; r < ROWS; r = r + 1u) {
        let i = first + own_slot(r);
        if (i < seq_len) {
            for (var c = 0u; c < PART_LANES; c = c + 1u) {
                let c4 = part_lane(c);
                if (c4 < LANES) { write4_out(base + i * DIM, c4, DIM, acc[r][c] / l[r]); }
            }
            if (part == 0u) { lse[bh * seq_len + i] = m[r] + log(l[r]); }
        }
    }
}
