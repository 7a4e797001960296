// What the two tile kernels (forward, backward_one_pass) share: their first seven bindings, the
// head width, the mask helpers and the tiles. Each kernel streams tiles of TILE rows of two buffers, A and B
// (keys and values, or queries and output gradients), through workgroup memory; its own file says how a row
// of each is read (`a_row` / `b_row`) and declares bindings 7 and up.
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> q: array<ROW>;
@group(0) @binding(2) var<storage, read_write> k: array<ROW>;
@group(0) @binding(3) var<storage, read_write> v: array<ROW>;
@group(0) @binding(4) var<storage, read_write> group_of: array<u32>;
@group(0) @binding(5) var<storage, read_write> allowed: array<u32>;
@group(0) @binding(6) var<storage, read_write> tile_class: array<u32>;

// The sizes the tile loops test against, copied from `params` once per invocation (`load_sizes`, the first
// statement of each tile kernel) into private variables, which stay in registers. Read from the storage
// buffer inside the loops, they were reloaded at every use (the compiler cannot keep a read_write buffer's
// value across the loops' stores), and lavapipe reads a storage buffer one invocation at a time: three such
// reads per score in the mask test alone.
var<private> seq_len: u32;
var<private> group_count: u32;
var<private> tile_count: u32;
var<private> walk_first: u32;
var<private> walk_end: u32;

fn load_sizes() {
    seq_len = params.seq;
    group_count = params.groups;
    tile_count = params.tiles;
    walk_first = params.walk_first;
    walk_end = min(params.walk_end, params.tiles);
}

// Each dispatch walks the other side's tiles walk_first … walk_end − 1 only: lavapipe ends all of an
// invocation's loops once they have run 65,535 iterations together, silently, so the host splits a long
// walk over several dispatches (fused_op.rs, DEFAULT_TILES_PER_DISPATCH). The state an invocation's own
// rows carry from one dispatch to the next (the forward's running softmax, the backward's dk/dv sums) goes
// through `carry` in f32, exactly, so the split does not change a bit. `resuming` / `finishing`: whether
// this dispatch continues a walk / ends it (the same in every invocation). Whether any walk is split is a
// compile-time constant ({{split_walk}}: one pipeline each way), so a shape walked in one dispatch gets no
// carry code at all: with it, lavapipe took 183 s instead of 83 s to compile the D = 64 kernels.
const SPLIT_WALK: bool = {{split_walk}}u != 0u;

fn resuming() -> bool {
    return SPLIT_WALK && walk_first > 0u;
}

fn finishing() -> bool {
    return !SPLIT_WALK || walk_end >= tile_count;
}

// The head width (one pipeline per width: the row accesses' lane tests fold away).
const DIM: u32 = {{dim}}u;

// The class of tile (qt, kt): one address for the whole workgroup, so every invocation reads the same value
// and takes the same branch around the barriers that follow. Read directly, not through a workgroup
// variable and workgroupUniformLoad: that load is two more barriers per tile, and lavapipe saves and
// restores every live register of each invocation at every barrier.
fn tile_kind(qt: u32, kt: u32) -> u32 {
    return tile_class[qt * tile_count + kt];
}

// The group of `token`; tokens past S are in group `group_count`, which meets nothing.
fn group_or_sentinel(token: u32) -> u32 {
    return select(group_count, group_of[min(token, seq_len - 1u)], token < seq_len);
}

// Whether a query of group `query` may attend to a key of group `key` in a tile of class `kind`. One of the
// two is the tile's token, which past S is in the sentinel group `group_count` and meets nothing.
// Branch-free (non-short-circuit `&`, clamped indices), like every per-element step of the tile loops:
// lavapipe compiles every compute shader as an LLVM coroutine, in time that grows steeply with its basic
// blocks, and the unrolled loops would multiply each branch.
fn pair_allowed(kind: u32, query: u32, key: u32) -> bool {
    let last = group_count - 1u;
    let pair = min(query, last) * group_count + min(key, last);
    return (max(query, key) < group_count) & ((kind == 1u) | (allowed[pair] != 0u));
}

// A tile's A and B rows (zero past S and D) and its tokens' groups, loaded once into workgroup memory by the
// workgroup and read from there by every invocation. Not faster on lavapipe: every invocation reading the
// rows straight from the storage buffers, with no barrier at all (README, "Trainer kernels").
//
// BUFFERS ({{buffers}}) tiles at a time. Two, used in turn (`half` = 0, 1, 0, …): a tile's loads go to the
// buffer the tile before last used, whose readers all passed the previous tile's barrier, so one barrier per
// tile suffices; lavapipe runs each invocation group as a coroutine that saves and restores every live
// register at each barrier, and the time to compile grows with them. One, when two do not fit the device's
// workgroup memory (attention/blocking.rs picks): then a tile's loads wait for the previous tile's readers at a
// barrier of their own. The arithmetic is the same either way, so are the results' bits.
const BUFFERS: u32 = {{buffers}}u;
var<workgroup> tile_a: array<vec4<f32>, {{tile_vec4s}}>;
var<workgroup> tile_b: array<vec4<f32>, {{tile_vec4s}}>;
var<workgroup> tile_groups: array<u32, BUFFERS * TILE>;

// The buffer the tile after one in `half` goes to.
fn next_half(half: u32) -> u32 {
    return select(0u, 1u - half, BUFFERS > 1u);
}

// The workgroup's invocations ({{invocations}}, a multiple of PARTS) own ROWS rows of their own side each
// (queries in the forward, keys in the backward) in groups of PARTS: the PARTS invocations of a group split
// each of its rows' vec4 lanes between them (lanes part, part + PARTS, …: PART_LANES each, the last of them
// zero where PARTS does not divide LANES), and add their partial dot products across the group (`across_parts`
// with subgroup operations, or through workgroup memory: each kernel says how). PARTS = 1 is the blocking for
// lavapipe, whose invocations run side by side in one thread and which pays for every workgroup-memory read
// in every invocation, so each invocation holds whole rows; GPUs keep fewer registers per invocation and
// split the head dimension (attention/blocking.rs). Group `slot` owns slots slot, slot + SLOTS, … of the
// workgroup's OWN rows, which span one or more tiles.
const INVOCATIONS: u32 = {{invocations}}u;
const ROWS: u32 = {{rows}}u;
const PARTS: u32 = {{parts}}u;
const SLOTS: u32 = INVOCATIONS / PARTS;
const OWN: u32 = SLOTS * ROWS;
const PART_LANES: u32 = (LANES + PARTS - 1u) / PARTS;
// A staged row's vec4s: LANES, padded with zeros to PARTS · PART_LANES.
const TILE_LANES: u32 = PARTS * PART_LANES;

// This invocation's group (`slot`) and its place in it (`part`), and its lane in its subgroup of
// BROADCAST_WIDTH (`lane`, used by BROADCAST only), set by `take_place` at the start.
var<private> slot: u32;
var<private> part: u32;
var<private> lane: u32;

fn take_place(lid: u32) {
    slot = lid / PARTS;
    part = lid % PARTS;
    lane = lid % BROADCAST_WIDTH;
}

// The own-row slot of this invocation's r-th row.
fn own_slot(r: u32) -> u32 {
    return r * SLOTS + slot;
}

// The row lane of this invocation's c-th vec4 (LANES or more: padding).
fn part_lane(c: u32) -> u32 {
    return c * PARTS + part;
}

// The sum of `values` (one per part, in part order) added as pairs, then pairs of pairs: the order in which
// subgroup butterflies add them (across_parts), so both ways give the same bits. Each level a loop of a
// compile-time trip count, which the compiler unrolls: lavapipe counts every iteration of a loop it runs
// against its limit of 65,535 per invocation (a loop doubling its step ran past it at S = 1024).
const LOG2_PARTS: u32 = {{log2_parts}}u;

fn pairwise_sum(values: array<f32, PARTS>) -> f32 {
    var v = values;
    for (var level = 1u; level <= LOG2_PARTS; level = level + 1u) {
        for (var i = 0u; i < (PARTS >> level); i = i + 1u) { v[i] = v[2u * i] + v[2u * i + 1u]; }
    }
    return v[0];
}

// The class of the tile that own row `own_row` (a token index, possibly past S) meets at the other side's
// tile `other`; the query side is `own_row`'s when `own_is_query`. 0 for rows in no tile.
fn row_tile_kind(own_row: u32, other: u32, own_is_query: bool) -> u32 {
    let own = own_row / TILE;
    let t = min(own, tile_count - 1u);
    let kind = select(tile_kind(other, t), tile_kind(t, other), own_is_query);
    return select(0u, kind, own < tile_count);
}

// The largest class over the workgroup's own tiles (own rows first … first + OWN − 1) at `other`: 0 when
// the other side's tile meets none of them. The same value in every invocation (it depends on the
// workgroup's rows only), so branching on it keeps the barriers uniform.
fn span_kind(first: u32, other: u32, own_is_query: bool) -> u32 {
    var kind = 0u;
    for (var t = 0u; t < OWN / TILE; t = t + 1u) {
        kind = max(kind, row_tile_kind(first + t * TILE, other, own_is_query));
    }
    return kind;
}

// The tile's TILE rows are loaded by all invocations: LOADERS of them per row (more than one only when the
// workgroup has more invocations than the tile has rows), each taking every LOADERS-th lane of it.
const LOADERS: u32 = max(1u, INVOCATIONS / TILE);

fn open_tile(tile: u32, lid: u32, base: u32, half: u32) {
    if (BUFFERS == 1u) { workgroupBarrier(); }
    for (var row = lid / LOADERS; row < TILE; row = row + INVOCATIONS / LOADERS) {
        let token = tile * TILE + row;
        let start = base + min(token, seq_len - 1u) * DIM;
        let inside = token < seq_len;
        let at = half * TILE + row;
        for (var c4 = lid % LOADERS; c4 < TILE_LANES; c4 = c4 + LOADERS) {
            let lane = min(c4, LANES - 1u);
            let real = inside & (c4 < LANES);
            tile_a[at * TILE_LANES + c4] = select(vec4<f32>(0.0), a_row(start, lane), real);
            tile_b[at * TILE_LANES + c4] = select(vec4<f32>(0.0), b_row(start, lane), real);
        }
        if (lid % LOADERS == 0u) { tile_groups[at] = group_or_sentinel(token); }
    }
    workgroupBarrier();
}

// Staged row jj's vec4s that this invocation multiplies: lanes part_lane(c), c < PART_LANES (`staged_a`,
// `staged_b`). Read straight from workgroup memory, each invocation its own; or, with BROADCAST
// ({{broadcast}}), once per subgroup: lane l of the BROADCAST_WIDTH invocations of a subgroup reads vec4s
// l, l + BROADCAST_WIDTH, … and subgroup broadcasts (`lane_values`, reduce_subgroup.wgsl) hand each to
// every lane. lavapipe reads workgroup memory one invocation at a time, so a row read by all 8 of its
// lanes costs 8 reads of each vec4, and a broadcast is a register move; every invocation of a tile loop
// reads the same row at the same time, so the subgroup's lanes share it. Only the loads change, not a
// bit of the results. Lanes past TILE_LANES read its last vec4, which no invocation takes.
const BROADCAST: bool = {{broadcast}}u != 0u;
// blocking.rs's BROADCAST_WIDTH, the width the launcher requires of the device's subgroups.
const BROADCAST_WIDTH: u32 = 8u;
const BROADCAST_LOADS: u32 = (TILE_LANES + BROADCAST_WIDTH - 1u) / BROADCAST_WIDTH;

fn staged_a(half: u32, jj: u32) -> array<vec4<f32>, PART_LANES> {
    return staged_row(false, half, jj);
}

fn staged_b(half: u32, jj: u32) -> array<vec4<f32>, PART_LANES> {
    return staged_row(true, half, jj);
}

// Row jj of the B tile (`of_b`, a constant at every call, so the branch folds away) or of the A tile.
fn staged_row(of_b: bool, half: u32, jj: u32) -> array<vec4<f32>, PART_LANES> {
    var row: array<vec4<f32>, PART_LANES>;
    if (BROADCAST) {
        var mine: array<vec4<f32>, BROADCAST_LOADS>;
        for (var m = 0u; m < BROADCAST_LOADS; m = m + 1u) {
            mine[m] = tile_at(of_b, half, jj, min(m * BROADCAST_WIDTH + lane, TILE_LANES - 1u));
        }
        return spread_lanes(mine);
    }
    for (var c = 0u; c < PART_LANES; c = c + 1u) { row[c] = tile_at(of_b, half, jj, part_lane(c)); }
    return row;
}

fn tile_at(of_b: bool, half: u32, jj: u32, c4: u32) -> vec4<f32> {
    if (of_b) { return tile_b_at(half, jj, c4); }
    return tile_a_at(half, jj, c4);
}

// From the subgroup's loads of a staged row (lane l's m-th is the row's vec4 m · BROADCAST_WIDTH + l), the
// vec4s this invocation takes: vec4 i goes to part i % PARTS as its lane i / PARTS. Every index is a
// constant once the loops are unrolled, so `row` stays in registers.
fn spread_lanes(mine: array<vec4<f32>, BROADCAST_LOADS>) -> array<vec4<f32>, PART_LANES> {
    var row: array<vec4<f32>, PART_LANES>;
    for (var m = 0u; m < BROADCAST_LOADS; m = m + 1u) {
        let values = lane_values(mine[m]);
        for (var l = 0u; l < BROADCAST_WIDTH; l = l + 1u) {
            let i = m * BROADCAST_WIDTH + l;
            let c = min(i / PARTS, PART_LANES - 1u);
            row[c] = select(row[c], values[l], (i < TILE_LANES) & (i % PARTS == part));
        }
    }
    return row;
}

fn tile_a_at(half: u32, jj: u32, c4: u32) -> vec4<f32> {
    return tile_a[(half * TILE + jj) * TILE_LANES + c4];
}

fn tile_b_at(half: u32, jj: u32, c4: u32) -> vec4<f32> {
    return tile_b[(half * TILE + jj) * TILE_LANES + c4];
}

fn tile_group_at(half: u32, jj: u32) -> u32 {
    return tile_groups[half * TILE + jj];
}
