// How a tile kernel adds a group's partial dot products (tiles.wgsl) without subgroup operations: through
// workgroup memory, which each kernel does itself around a barrier (SUBGROUP_REDUCE false). With PARTS = 1
// there is nothing to add and `across_parts` is the value itself.
const SUBGROUP_REDUCE: bool = false;

fn across_parts(x: f32) -> f32 {
    return x;
}
