// Mask helpers of the tile kernels; they expect `params`, `group_of`, `allowed` and `tile_class` bindings.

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
