// How a tile kernel adds a group's partial dot products (tiles.wgsl) without subgroup operations: through
// workgroup memory, which each kernel does itself around a barrier (SUBGROUP_REDUCE false). With PARTS = 1
// there is nothing to add and `across_parts` is the value itself.
const SUBGROUP_REDUCE: bool = false;

fn across_parts(x: f32) -> f32 {
    return x;
}

// Without subgroup operations there are no broadcasts: the launcher never sets tiles.wgsl's BROADCAST with
// this file (cube_launch.rs, `tile_source`), so this is never called; x in every slot keeps it well-typed.
fn lane_values(x: vec4<f32>) -> array<vec4<f32>, BROADCAST_WIDTH> {
    return array<vec4<f32>, BROADCAST_WIDTH>(x, x, x, x, x, x, x, x);
}
