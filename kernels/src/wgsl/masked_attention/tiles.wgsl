// What the three tile kernels (forward, backward_dq, backward_dkdv) share: their first seven bindings, the
// workgroup tiles, the mask helpers and the key-tile load (which uses the q/k/v row access every tile kernel
// instantiates). Each kernel's own file declares bindings 7 and up.
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> q: array<f32>;
@group(0) @binding(2) var<storage, read_write> k: array<f32>;
@group(0) @binding(3) var<storage, read_write> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> group_of: array<u32>;
@group(0) @binding(5) var<storage, read_write> allowed: array<u32>;
@group(0) @binding(6) var<storage, read_write> tile_class: array<u32>;

// The head width (one pipeline per width: the row accesses' lane tests fold away).
const DIM: u32 = {{dim}}u;

// Two tiles of TILE rows × LANES vec4 (keys and values, or queries and output gradients), zero past S and D,
// and the group of each of the tile's TILE tokens, read once per tile.
var<workgroup> tile_a: array<vec4<f32>, {{tile_vec4s}}>;
var<workgroup> tile_b: array<vec4<f32>, {{tile_vec4s}}>;
var<workgroup> tile_groups: array<u32, TILE>;
var<workgroup> class_shared: u32;

// The class of tile (qt, kt), read once and shared so the whole workgroup takes the same branch.
fn tile_kind(qt: u32, kt: u32, lid: u32) -> u32 {
    if (lid == 0u) { class_shared = tile_class[qt * params.tiles + kt]; }
    return workgroupUniformLoad(&class_shared);
}

// Whether this invocation's token (group `own_group`) and the tile's token `jj` may meet: key_allowed when the
// own token is the query, query_allowed when it is the key. Tokens past S are in group `params.groups`, which
// meets nothing. Branch-free (non-short-circuit `&`, a clamped index), like every per-element step of the
// tile loops: lavapipe compiles a shader with barriers as a coroutine, in time that grows with its basic
// blocks, and the unrolled loops would multiply each branch by TILE.
fn key_allowed(kind: u32, own_group: u32, jj: u32) -> bool {
    let other = tile_groups[jj];
    let pair = own_group * params.groups + min(other, params.groups - 1u);
    return (other < params.groups) & ((kind == 1u) | (allowed[pair] != 0u));
}

fn query_allowed(kind: u32, own_group: u32, ii: u32) -> bool {
    let other = tile_groups[ii];
    let pair = min(other, params.groups - 1u) * params.groups + own_group;
    return (other < params.groups) & ((kind == 1u) | (allowed[pair] != 0u));
}

// The group of token `tile * TILE + lid` into tile_groups.
fn load_tile_group(tile: u32, lid: u32) {
    let token = tile * TILE + lid;
    tile_groups[lid] = select(params.groups, group_of[min(token, params.seq - 1u)], token < params.seq);
}

// Keys (into tile_a) and values (into tile_b) of key tile kt with their groups: invocation lid loads one row.
fn load_key_tile(kt: u32, lid: u32, base: u32, d: u32) {
    let key = kt * TILE + lid;
    let start = base + min(key, params.seq - 1u) * d;
    let inside = key < params.seq;
    for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
        tile_a[lid * LANES + c4] = select(vec4<f32>(0.0), read4_k(start, c4, d), inside);
        tile_b[lid * LANES + c4] = select(vec4<f32>(0.0), read4_v(start, c4, d), inside);
    }
    load_tile_group(kt, lid);
}
