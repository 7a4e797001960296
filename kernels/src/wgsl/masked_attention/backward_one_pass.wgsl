// All three gradients in one pass over the score tiles: each tile's scores and softmax gradient are computed
// once, not once for dq and again for dk/dv (5 products of 16 × 16 × D per tile instead of 7).
//   dv[j] = Σ_i p_ij dout_i;  dk[j] = scale · Σ_i ds_ij q_i;  dq[i] = scale · Σ_j ds_ij k_j,
//   ds_ij = p_ij (dout_i · v_j − delta_i).
// Workgroup (chunk, bh) takes the spans of OWN keys chunk, chunk + chunks, … of one (batch, head), one span
// per dispatch (params.span_pass: lavapipe ends every loop of an invocation once all of them together have
// run 65,535 iterations, so one dispatch must not walk all the spans of a long sequence), and a span's walk
// over the query tiles split over dispatches too (tiles.wgsl: walk_first … walk_end, dk/dv in `carry`); each
// invocation owns ROWS of a span's keys (tiles.wgsl) and holds their k, v and dk/dv sums in registers while
// the query tiles (A = q, B = dout) stream through tiles.wgsl, so each element read from workgroup memory
// serves ROWS products. Each tile's ds goes to workgroup memory; then each invocation sums the dq
// contributions of its share of the tile's query rows and dq's vec4 columns (DQ_ROW_GROUPS below) over the
// span's keys into the chunk's own f32 partial (dq_partial[chunk]). Each element has one writer, adding in
// tile order, so the result does not depend on scheduling; backward_dq_sum.wgsl adds the chunks' partials
// in chunk order. Query tiles that meet none of a span's keys are
// skipped; loops as common.wgsl says. Where a group's parts split the head dimension (tiles.wgsl), each
// invocation holds its lanes of its keys' rows, and a query's partial scores and dout · v go across the group
// with subgroup operations or through `exchange` (one barrier per query); the ds of a group's keys is
// written by its part 0.
@group(0) @binding(7) var<storage, read_write> dout: array<ROW>;
@group(0) @binding(8) var<storage, read_write> lse: array<f32>;
@group(0) @binding(9) var<storage, read_write> delta: array<f32>;
@group(0) @binding(10) var<storage, read_write> dk: array<ROW>;
@group(0) @binding(11) var<storage, read_write> dv: array<ROW>;
// [chunks][BH][tiles · TILE rows][DQ_STRIDE vec4 columns]: rows past S and columns past D are padding, added
// to but never summed, so the dq sums need no bounds tests.
@group(0) @binding(12) var<storage, read_write> dq_partial: array<vec4<f32>>;
// Each own key's dk and dv sums between the dispatches of a split walk over the query tiles (tiles.wgsl):
// [BH][spans · OWN keys][dk's LANES vec4s, then dv's]. A one-element dummy when there is one dispatch.
@group(0) @binding(13) var<storage, read_write> carry: array<vec4<f32>>;

// The dq sums split a query tile's TILE rows into DQ_ROW_GROUPS groups ({{dq_row_groups}}: 1, 2 or 4, so a
// group's rows are whole vec4s of ds_tile) of DQ_ROWS, and the row's vec4 columns among the
// DQ_COLUMN_SLOTS invocations of each group: invocation lid takes rows dq_rows_first … of its group
// lid / DQ_COLUMN_SLOTS and columns lid % DQ_COLUMN_SLOTS + c · DQ_COLUMN_SLOTS, DQ_COLUMNS of them
// ({{dq_columns}}). The partials' rows are DQ_STRIDE vec4s (padding columns included). Workgroups with no
// more invocations than a row has vec4s take whole tile columns (one group): lavapipe pays for every
// workgroup-memory read in every invocation, and a key's vec4 read that way serves all TILE query rows.
const DQ_ROW_GROUPS: u32 = {{dq_row_groups}}u;
const DQ_ROWS: u32 = TILE / DQ_ROW_GROUPS;
const DQ_COLUMN_SLOTS: u32 = INVOCATIONS / DQ_ROW_GROUPS;
const DQ_COLUMNS: u32 = {{dq_columns}}u;
const DQ_STRIDE: u32 = DQ_COLUMNS * DQ_COLUMN_SLOTS;

fn a_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_q(start, c4, DIM);
}

fn b_row(start: u32, c4: u32) -> vec4<f32> {
    return read4_dout(start, c4, DIM);
}

// The ds of BUFFERS tiles (tiles.wgsl), [half][key][query], so one vec4 holds a key's ds for four queries
// (see the query-tile loop). The dq sums read the span's k rows straight from `k`: staging them here too
// took OWN · D · 4 bytes more (16 KiB at D = 64, which put the kernel past the 32 KiB some devices have),
// and was no faster on lavapipe (S = 1024, D = 64, against Burn in the same run; README, "Trainer kernels").
var<workgroup> ds_tile: array<vec4<f32>, BUFFERS * OWN * TILE / 4u>;

// Each own key's partial (score, dout · v) of one query, per part, for the groups that add them through
// workgroup memory (PARTS > 1 without subgroups): [query parity][own slot · PARTS + part]. One element
// otherwise ({{exchange_len}}).
var<workgroup> exchange: array<vec2<f32>, {{exchange_len}}>;

const PARTIALS_IN_WORKGROUP: bool = PARTS > 1u && !SUBGROUP_REDUCE;

// The ds of key jj (of the span) for this invocation's dq rows dq_rows_first … in buffer `done`, as
// DQ_ROWS / 4 vec4s. With BROADCAST and one group of dq rows every invocation of a subgroup reads the same
// TILE / 4 vec4s, so lanes 0 … TILE / 4 − 1 read one each and broadcast it (tiles.wgsl).
fn ds_of_key(done: u32, jj: u32, dq_rows_first: u32) -> array<vec4<f32>, DQ_ROWS / 4u> {
    var ds4: array<vec4<f32>, DQ_ROWS / 4u>;
    let row = (done * OWN + jj) * (TILE / 4u) + dq_rows_first / 4u;
    if (BROADCAST && DQ_ROW_GROUPS == 1u) {
        let values = lane_values(ds_tile[row + min(lane, DQ_ROWS / 4u - 1u)]);
        for (var i4 = 0u; i4 < DQ_ROWS / 4u; i4 = i4 + 1u) { ds4[i4] = values[i4]; }
        return ds4;
    }
    for (var i4 = 0u; i4 < DQ_ROWS / 4u; i4 = i4 + 1u) { ds4[i4] = ds_tile[row + i4]; }
    return ds4;
}

// Own key r's (score, dout · v) from its group's partials in `exchange` half `parity`.
fn group_sums(parity: u32, r: u32) -> vec2<f32> {
    var scores: array<f32, PARTS>;
    var products: array<f32, PARTS>;
    for (var p = 0u; p < PARTS; p = p + 1u) {
        let partial = exchange[(parity * OWN + own_slot(r)) * PARTS + p];
        scores[p] = partial.x;
        products[p] = partial.y;
    }
    return vec2<f32>(pairwise_sum(scores), pairwise_sum(products));
}

// Vec4 column `c4` of the span's key `jj` (unscaled; zero past S) for the dq sums.
fn span_key(base: u32, first: u32, jj: u32, c4: u32) -> vec4<f32> {
    let j = first + jj;
    return select(vec4<f32>(0.0), read4_k(base + min(j, seq_len - 1u) * DIM, c4, DIM), j < seq_len);
}

@compute @workgroup_size({{invocations}})
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    load_sizes();
    take_place(lid);
    let scale = params.scale;
    let chunk = wid.x;
    let bh = wid.y;
    let base = bh * seq_len * DIM;
    let padded_rows = tile_count * TILE;
    let partial = (chunk * (params.rows / seq_len) + bh) * padded_rows * DQ_STRIDE;
    // The columns this invocation will add to, in the rows of this dispatch's query tiles, zeroed by the
    // first span's dispatches (the next spans' add to them in span order).
    let column_slot = lid % DQ_COLUMN_SLOTS;
    let dq_rows_first = lid / DQ_COLUMN_SLOTS * DQ_ROWS;
    if (params.span_pass == 0u) {
        for (var row = walk_first * TILE + dq_rows_first; row < walk_end * TILE; row = row + TILE) {
            for (var i = 0u; i < DQ_ROWS; i = i + 1u) {
                for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                    dq_partial[partial + (row + i) * DQ_STRIDE + c * DQ_COLUMN_SLOTS + column_slot] = vec4<f32>(0.0);
                }
            }
        }
    }
    let spans = (seq_len + OWN - 1u) / OWN;
    // This dispatch's span of the chunk, if it has one: a loop of at most one trip.
    let pass_first = params.span_pass * params.chunks + chunk;
    let pass_end = min(spans, pass_first + 1u);
    for (var span = pass_first; span < pass_end; span = span + 1u) {
        let first = span * OWN;
        var krow: array<array<vec4<f32>, PART_LANES>, ROWS>;
        var vrow: array<array<vec4<f32>, PART_LANES>, ROWS>;
        var dk_acc: array<array<vec4<f32>, PART_LANES>, ROWS>;
        var dv_acc: array<array<vec4<f32>, PART_LANES>, ROWS>;
        var key_group: array<u32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let key_slot = own_slot(r);
            let j = first + key_slot;
            let row = min(j, seq_len - 1u);
            key_group[r] = group_or_sentinel(j);
            for (var c = 0u; c < PART_LANES; c = c + 1u) {
                let c4 = part_lane(c);
                let lane = min(c4, LANES - 1u);
                let real = c4 < LANES;
                krow[r][c] = select(vec4<f32>(0.0), span_key(base, first, key_slot, lane), real) * scale;
                vrow[r][c] = select(vec4<f32>(0.0), read4_v(base + row * DIM, lane, DIM), real);
                dk_acc[r][c] = vec4<f32>(0.0);
                dv_acc[r][c] = vec4<f32>(0.0);
            }
        }
        let carried = (bh * spans * OWN + first) * 2u * LANES;
        if (resuming()) {
            for (var r = 0u; r < ROWS; r = r + 1u) {
                let at = carried + own_slot(r) * 2u * LANES;
                for (var c = 0u; c < PART_LANES; c = c + 1u) {
                    let c4 = part_lane(c);
                    let lane = min(c4, LANES - 1u);
                    dk_acc[r][c] = select(vec4<f32>(0.0), carry[at + lane], c4 < LANES);
                    dv_acc[r][c] = select(vec4<f32>(0.0), carry[at + LANES + lane], c4 < LANES);
                }
            }
        }
        // Step qt loads query tile qt (when it meets the span) and, after that tile's barrier, adds the dq
        // contributions of the tile before it, whose ds every invocation has written by then; the extra
        // last step only adds those of the last tile. So each tile costs one barrier (tiles.wgsl).
        var half = 0u;
        var pending = false;
        var pending_qt = 0u;
        for (var qt = walk_first; qt <= walk_end; qt = qt + 1u) {
            let last_step = qt == walk_end;
            let span_class = select(span_kind(first, min(qt, tile_count - 1u), false), 0u, last_step);
            if (span_class == 0u && !last_step) { continue; }
            if (last_step) {
                if (!pending) { break; }
                workgroupBarrier();
            } else {
                open_tile(qt, lid, base, half);
            }
            if (pending) {
                // The previous tile's ds: in the other half of ds_tile, or with one buffer in the only one.
                let done = next_half(half);
                var dq_acc: array<array<vec4<f32>, DQ_COLUMNS>, DQ_ROWS>;
                for (var i = 0u; i < DQ_ROWS; i = i + 1u) {
                    for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) { dq_acc[i][c] = vec4<f32>(0.0); }
                }
                // Every private array here is indexed by the induction variable of a loop whose trip count is
                // the array's length, which makes the shader compiler unroll the loop and keep the array in
                // registers; an index like i4 * 4 + e left dq_acc an array indexed at run time, which lavapipe
                // reads and writes one invocation at a time (it was the profile's hottest loop).
                for (var jj = 0u; jj < OWN; jj = jj + 1u) {
                    var key: array<vec4<f32>, DQ_COLUMNS>;
                    for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                        // A padding column reads the row's last lane; its sums are never read.
                        key[c] = span_key(base, first, jj, min(c * DQ_COLUMN_SLOTS + column_slot, LANES - 1u));
                    }
                    let ds4 = ds_of_key(done, jj, dq_rows_first);
                    for (var i = 0u; i < DQ_ROWS; i = i + 1u) {
                        let ds_ij = ds4[i / 4u][i % 4u];
                        for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                            dq_acc[i][c] = dq_acc[i][c] + ds_ij * key[c];
                        }
                    }
                }
                let tile_rows = partial + (pending_qt * TILE + dq_rows_first) * DQ_STRIDE;
                for (var i = 0u; i < DQ_ROWS; i = i + 1u) {
                    for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                        let at = tile_rows + i * DQ_STRIDE + c * DQ_COLUMN_SLOTS + column_slot;
                        dq_partial[at] = dq_partial[at] + dq_acc[i][c];
                    }
                }
            }
            // With one buffer, this tile's ds overwrites the previous tile's, which the sums above read.
            if (BUFFERS == 1u) { workgroupBarrier(); }
            if (last_step) { break; }
            var kind: array<u32, ROWS>;
            for (var r = 0u; r < ROWS; r = r + 1u) { kind[r] = row_tile_kind(first + own_slot(r), qt, false); }
            for (var ii = 0u; ii < TILE; ii = ii + 1u) {
                // The query's row statistics: one address for the whole workgroup (a broadcast read).
                let query = bh * seq_len + min(qt * TILE + ii, seq_len - 1u);
                let query_lse = lse[query];
                let query_delta = delta[query];
                let query_group = tile_group_at(half, ii);
                var s4: array<vec4<f32>, ROWS>;
                var dp4: array<vec4<f32>, ROWS>;
                for (var r = 0u; r < ROWS; r = r + 1u) {
                    s4[r] = vec4<f32>(0.0);
                    dp4[r] = vec4<f32>(0.0);
                }
                // The query's q and dout rows (this part's lanes), read from workgroup memory once for both
                // steps.
                let qv = staged_a(half, ii);
                let doutv = staged_b(half, ii);
                for (var c = 0u; c < PART_LANES; c = c + 1u) {
                    for (var r = 0u; r < ROWS; r = r + 1u) {
                        s4[r] = s4[r] + qv[c] * krow[r][c];
                        dp4[r] = dp4[r] + doutv[c] * vrow[r][c];
                    }
                }
                var sums: array<vec2<f32>, ROWS>;
                for (var r = 0u; r < ROWS; r = r + 1u) {
                    let s_part = (s4[r].x + s4[r].y) + (s4[r].z + s4[r].w);
                    let dp_part = (dp4[r].x + dp4[r].y) + (dp4[r].z + dp4[r].w);
                    sums[r] = vec2<f32>(across_parts(s_part), across_parts(dp_part));
                    if (PARTIALS_IN_WORKGROUP) {
                        exchange[((ii % 2u) * OWN + own_slot(r)) * PARTS + part] = sums[r];
                    }
                }
                if (PARTIALS_IN_WORKGROUP) {
                    // A query's partials go to the half of `exchange` its parity picks: the next query's
                    // writes go to the other half, and the one after it comes after the next barrier, which
                    // every part reaches only once it has read this query's.
                    workgroupBarrier();
                    for (var r = 0u; r < ROWS; r = r + 1u) { sums[r] = group_sums(ii % 2u, r); }
                }
                var p: array<f32, ROWS>;
                var ds: array<f32, ROWS>;
                for (var r = 0u; r < ROWS; r = r + 1u) {
                    p[r] = select(0.0, exp(sums[r].x - query_lse), pair_allowed(kind[r], query_group, key_group[r]));
                    ds[r] = p[r] * (sums[r].y - query_delta);
                    if (part == 0u) {
                        ds_tile[((half * OWN + own_slot(r)) * TILE + ii) / 4u][ii % 4u] = ds[r];
                    }
                }
                for (var c = 0u; c < PART_LANES; c = c + 1u) {
                    let q4 = qv[c];
                    let dout4 = doutv[c];
                    for (var r = 0u; r < ROWS; r = r + 1u) {
                        dv_acc[r][c] = dv_acc[r][c] + p[r] * dout4;
                        dk_acc[r][c] = dk_acc[r][c] + ds[r] * q4;
                    }
                }
            }
            pending = true;
            pending_qt = qt;
            half = next_half(half);
        }
        if (!finishing()) {
            for (var r = 0u; r < ROWS; r = r + 1u) {
                let at = carried + own_slot(r) * 2u * LANES;
                for (var c = 0u; c < PART_LANES; c = c + 1u) {
                    let c4 = part_lane(c);
                    if (c4 < LANES) {
                        carry[at + c4] = dk_acc[r][c];
                        carry[at + LANES + c4] = dv_acc[r][c];
                    }
                }
            }
        }
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let j = first + own_slot(r);
            if (j < seq_len && finishing()) {
                for (var c = 0u; c < PART_LANES; c = c + 1u) {
                    let c4 = part_lane(c);
                    if (c4 < LANES) {
                        write4_dk(base + j * DIM, c4, DIM, dk_acc[r][c] * scale);
                        write4_dv(base + j * DIM, c4, DIM, dv_acc[r][c]);
                    }
                }
            }
        }
    }
}
