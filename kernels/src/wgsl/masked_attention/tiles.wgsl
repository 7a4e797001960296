// What the three tile kernels (forward, backward_dq, backward_dkdv) share: their first seven bindings, the
// workgroup tiles, the mask helpers and the key-tile load (which uses the q/k/v row access every tile
// kernel instantiates). Each kernel's own file declares bindings 7 and up.
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> q: array<f32>;
@group(0) @binding(2) var<storage, read_write> k: array<f32>;
@group(0) @binding(3) var<storage, read_write> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> group_of: array<u32>;
@group(0) @binding(5) var<storage, read_write> allowed: array<u32>;
@group(0) @binding(6) var<storage, read_write> tile_class: array<u32>;

var<workgroup> tile_a: array<vec4<f32>, 512>;   // 16 rows × MAX_D4
var<workgroup> tile_b: array<vec4<f32>, 512>;
var<workgroup> class_shared: u32;

fn pair_allowed(i: u32, j: u32) -> bool {
    return allowed[group_of[i] * params.groups + group_of[j]] != 0u;
}

// The class of tile (qt, kt), read once and shared so the whole workgroup takes the same branch.
fn tile_kind(qt: u32, kt: u32, lid: u32) -> u32 {
    if (lid == 0u) { class_shared = tile_class[qt * params.tiles + kt]; }
    return workgroupUniformLoad(&class_shared);
}

// Keys (into tile_a) and values (into tile_b) of key tile kt: invocation lid loads one row, zeros past S.
fn load_key_tile(kt: u32, lid: u32, base: u32, d: u32, d4: u32) {
    let key = kt * TILE + lid;
    for (var c4 = 0u; c4 < d4; c4 = c4 + 1u) {
        var kv = vec4<f32>(0.0);
        var vv = vec4<f32>(0.0);
        if (key < params.seq) {
            kv = read4_k(base + key * d, c4, d);
            vv = read4_v(base + key * d, c4, d);
        }
        tile_a[lid * MAX_D4 + c4] = kv;
        tile_b[lid * MAX_D4 + c4] = vv;
    }
}
