// dq[row] = scale · Σ_chunk dq_partial[chunk][row], the chunks added in chunk order (backward_one_pass.wgsl).
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> dq_partial: array<f32>;
@group(0) @binding(2) var<storage, read_write> dq: array<IO>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * params.row_items;
    if (row >= params.rows) { return; }
    for (var c = 0u; c < params.dim; c = c + 1u) {
        var sum = 0.0;
        for (var chunk = 0u; chunk < params.chunks; chunk = chunk + 1u) {
            sum = sum + dq_partial[(chunk * params.rows + row) * params.dim + c];
        }
        dq[row * params.dim + c] = IO(sum * params.scale);
    }
}
