// How a tile kernel adds a group's partial dot products (tiles.wgsl) with subgroup operations (wgpu's
// SUBGROUP): butterflies over the group's PARTS invocations, which are consecutive invocation indices and so
// in one subgroup (the launcher takes this path only where the subgroup width is at least PARTS, a power of
// two, and each subgroup is a run of consecutive invocations, as on every Vulkan, Metal and D3D12 GPU for a
// one-dimensional workgroup). At each step the two partners add the same two values (in either order:
// addition commutes), so every part ends with the same bits, and with those of tiles.wgsl's `pairwise_sum`.
const SUBGROUP_REDUCE: bool = true;

fn across_parts(x: f32) -> f32 {
    var sum = x;
    for (var level = 0u; level < LOG2_PARTS; level = level + 1u) {
        sum = sum + subgroupShuffleXor(sum, 1u << level);
    }
    return sum;
}

// The value x of each of the subgroup's BROADCAST_WIDTH lanes, in lane order (tiles.wgsl's BROADCAST).
fn lane_values(x: vec4<f32>) -> array<vec4<f32>, BROADCAST_WIDTH> {
    return array<vec4<f32>, BROADCAST_WIDTH>(
        subgroupBroadcast(x, 0u), subgroupBroadcast(x, 1u), subgroupBroadcast(x, 2u), subgroupBroadcast(x, 3u),
        subgroupBroadcast(x, 4u), subgroupBroadcast(x, 5u), subgroupBroadcast(x, 6u), subgroupBroadcast(x, 7u),
    );
}
