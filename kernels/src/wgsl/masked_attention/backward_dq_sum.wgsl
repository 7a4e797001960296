// dq[row] = scale · Σ_chunk dq_partial[chunk][row], the chunks added in chunk order (backward_one_pass.wgsl,
// whose padded layout this reads: rows of tiles · TILE per (chunk, batch·head), {{dq_stride}} vec4s each).
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> dq_partial: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dq: array<ROW>;

const DQ_STRIDE: u32 = {{dq_stride}}u;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * params.row_items;
    if (row >= params.rows) { return; }
    let batch_heads = params.rows / params.seq;
    let padded_rows = params.tiles * TILE;
    let bh = row / params.seq;
    let i = row % params.seq;
    for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
        var sum = vec4<f32>(0.0);
        for (var chunk = 0u; chunk < params.chunks; chunk = chunk + 1u) {
            sum = sum + dq_partial[((chunk * batch_heads + bh) * padded_rows + i) * DQ_STRIDE + c4];
        }
        write4_dq(row * params.dim, c4, params.dim, sum * params.scale);
    }
}
