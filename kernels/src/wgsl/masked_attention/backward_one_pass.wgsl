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
// contributions of all the tile's query rows over the span's keys for its own vec4 columns of dq (columns
// lid, lid + INVOCATIONS, …: DQ_COLUMNS of them) into the chunk's own f32 partial (dq_partial[chunk]). Each
// element has one writer, adding in tile order, so the result does not depend on scheduling;
// backward_dq_sum.wgsl adds the chunks' partials in chunk order. Split by columns rather than by query rows:
// lavapipe pays for every workgroup-memory read in every invocation, and a key's vec4 read this way serves
// all TILE query rows, not TILE / INVOCATIONS of them. Query tiles that meet none of a span's keys are
// skipped; loops as common.wgsl says.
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

// Vec4 columns of dq per invocation, and the partials' row stride in vec4s ({{dq_columns}} =
// ceil(LANES / INVOCATIONS), set by the launcher).
const DQ_COLUMNS: u32 = {{dq_columns}}u;
const DQ_STRIDE: u32 = DQ_COLUMNS * INVOCATIONS;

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

// Vec4 column `c4` of the span's key `jj` (unscaled; zero past S) for the dq sums.
fn span_key(base: u32, first: u32, jj: u32, c4: u32) -> vec4<f32> {
    let j = first + jj;
    return select(vec4<f32>(0.0), read4_k(base + min(j, seq_len - 1u) * DIM, c4, DIM), j < seq_len);
}

@compute @workgroup_size({{invocations}})
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    load_sizes();
    let scale = params.scale;
    let chunk = wid.x;
    let bh = wid.y;
    let base = bh * seq_len * DIM;
    let padded_rows = tile_count * TILE;
    let partial = (chunk * (params.rows / seq_len) + bh) * padded_rows * DQ_STRIDE;
    // The columns this invocation will add to, in the rows of this dispatch's query tiles, zeroed by the
    // first span's dispatches (the next spans' add to them in span order).
    if (params.span_pass == 0u) {
        for (var row = walk_first * TILE; row < walk_end * TILE; row = row + 1u) {
            for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                dq_partial[partial + row * DQ_STRIDE + c * INVOCATIONS + lid] = vec4<f32>(0.0);
            }
        }
    }
    let spans = (seq_len + OWN - 1u) / OWN;
    // This dispatch's span of the chunk, if it has one: a loop of at most one trip.
    let pass_first = params.span_pass * params.chunks + chunk;
    let pass_end = min(spans, pass_first + 1u);
    for (var span = pass_first; span < pass_end; span = span + 1u) {
        let first = span * OWN;
        var krow: array<array<vec4<f32>, LANES>, ROWS>;
        var vrow: array<array<vec4<f32>, LANES>, ROWS>;
        var dk_acc: array<array<vec4<f32>, LANES>, ROWS>;
        var dv_acc: array<array<vec4<f32>, LANES>, ROWS>;
        var key_group: array<u32, ROWS>;
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let slot = r * INVOCATIONS + lid;
            let j = first + slot;
            let row = min(j, seq_len - 1u);
            key_group[r] = group_or_sentinel(j);
            for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                krow[r][c4] = span_key(base, first, slot, c4) * scale;
                vrow[r][c4] = read4_v(base + row * DIM, c4, DIM);
                dk_acc[r][c4] = vec4<f32>(0.0);
                dv_acc[r][c4] = vec4<f32>(0.0);
            }
        }
        let carried = (bh * spans * OWN + first) * 2u * LANES;
        if (resuming()) {
            for (var r = 0u; r < ROWS; r = r + 1u) {
                let at = carried + (r * INVOCATIONS + lid) * 2u * LANES;
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                    dk_acc[r][c4] = carry[at + c4];
                    dv_acc[r][c4] = carry[at + LANES + c4];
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
                var dq_acc: array<array<vec4<f32>, DQ_COLUMNS>, TILE>;
                for (var ii = 0u; ii < TILE; ii = ii + 1u) {
                    for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) { dq_acc[ii][c] = vec4<f32>(0.0); }
                }
                // Every private array here is indexed by the induction variable of a loop whose trip count is
                // the array's length, which makes the shader compiler unroll the loop and keep the array in
                // registers; an index like i4 * 4 + e left dq_acc an array indexed at run time, which lavapipe
                // reads and writes one invocation at a time (it was the profile's hottest loop).
                for (var jj = 0u; jj < OWN; jj = jj + 1u) {
                    var key: array<vec4<f32>, DQ_COLUMNS>;
                    for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                        // A padding column reads the row's last lane; its sums are never read.
                        key[c] = span_key(base, first, jj, min(c * INVOCATIONS + lid, LANES - 1u));
                    }
                    var ds4: array<vec4<f32>, TILE / 4u>;
                    for (var i4 = 0u; i4 < TILE / 4u; i4 = i4 + 1u) {
                        ds4[i4] = ds_tile[(done * OWN + jj) * (TILE / 4u) + i4];
                    }
                    for (var ii = 0u; ii < TILE; ii = ii + 1u) {
                        let ds_ij = ds4[ii / 4u][ii % 4u];
                        for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                            dq_acc[ii][c] = dq_acc[ii][c] + ds_ij * key[c];
                        }
                    }
                }
                let tile_rows = partial + pending_qt * TILE * DQ_STRIDE;
                for (var ii = 0u; ii < TILE; ii = ii + 1u) {
                    for (var c = 0u; c < DQ_COLUMNS; c = c + 1u) {
                        let at = tile_rows + ii * DQ_STRIDE + c * INVOCATIONS + lid;
                        dq_partial[at] = dq_partial[at] + dq_acc[ii][c];
                    }
                }
            }
            // With one buffer, this tile's ds overwrites the previous tile's, which the sums above read.
            if (BUFFERS == 1u) { workgroupBarrier(); }
            if (last_step) { break; }
            var kind: array<u32, ROWS>;
            for (var r = 0u; r < ROWS; r = r + 1u) { kind[r] = row_tile_kind(first + r * INVOCATIONS + lid, qt, false); }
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
                // The query's q and dout rows, read from workgroup memory once for both steps.
                var qv: array<vec4<f32>, LANES>;
                var doutv: array<vec4<f32>, LANES>;
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                    let q4 = tile_a_at(half, ii, c4);
                    let dout4 = tile_b_at(half, ii, c4);
                    qv[c4] = q4;
                    doutv[c4] = dout4;
                    for (var r = 0u; r < ROWS; r = r + 1u) {
                        s4[r] = s4[r] + q4 * krow[r][c4];
                        dp4[r] = dp4[r] + dout4 * vrow[r][c4];
                    }
                }
                var p: array<f32, ROWS>;
                var ds: array<f32, ROWS>;
                for (var r = 0u; r < ROWS; r = r + 1u) {
                    let s = (s4[r].x + s4[r].y) + (s4[r].z + s4[r].w);
                    let dp = (dp4[r].x + dp4[r].y) + (dp4[r].z + dp4[r].w);
                    p[r] = select(0.0, exp(s - query_lse), pair_allowed(kind[r], query_group, key_group[r]));
                    ds[r] = p[r] * (dp - query_delta);
                    ds_tile[((half * OWN + r * INVOCATIONS + lid) * TILE + ii) / 4u][ii % 4u] = ds[r];
                }
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                    let q4 = qv[c4];
                    let dout4 = doutv[c4];
                    for (var r = 0u; r < ROWS; r = r + 1u) {
                        dv_acc[r][c4] = dv_acc[r][c4] + p[r] * dout4;
                        dk_acc[r][c4] = dk_acc[r][c4] + ds[r] * q4;
                    }
                }
            }
            pending = true;
            pending_qt = qt;
            half = next_half(half);
        }
        if (!finishing()) {
            for (var r = 0u; r < ROWS; r = r + 1u) {
                let at = carried + (r * INVOCATIONS + lid) * 2u * LANES;
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                    carry[at + c4] = dk_acc[r][c4];
                    carry[at + LANES + c4] = dv_acc[r][c4];
                }
            }
        }
        for (var r = 0u; r < ROWS; r = r + 1u) {
            let j = first + r * INVOCATIONS + lid;
            if (j < seq_len && finishing()) {
                for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
                    write4_dk(base + j * DIM, c4, DIM, dk_acc[r][c4] * scale);
                    write4_dv(base + j * DIM, c4, DIM, dv_acc[r][c4]);
                }
            }
        }
    }
}
