// delta[row] = dout[row] · out[row], the per-row term of the softmax gradient.
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> dout: array<IO>;
@group(0) @binding(2) var<storage, read_write> out: array<IO>;
@group(0) @binding(3) var<storage, read_write> delta: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * params.row_items;
    if (row >= params.rows) { return; }
    var sum = 0.0;
    for (var c = 0u; c < params.dim; c = c + 1u) {
        sum = sum + f32(dout[row * params.dim + c]) * f32(out[row * params.dim + c]);
    }
    delta[row] = sum;
}
