// delta[row] = dout[row] · out[row], the per-row term of the softmax gradient, summed element by element in
// order (the row readers give zeros past D).
@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> dout: array<ROW>;
@group(0) @binding(2) var<storage, read_write> out: array<ROW>;
@group(0) @binding(3) var<storage, read_write> delta: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * params.row_items;
    if (row >= params.rows) { return; }
    var sum = 0.0;
    for (var c4 = 0u; c4 < LANES; c4 = c4 + 1u) {
        let a = read4_dout(row * params.dim, c4, params.dim);
        let b = read4_out(row * params.dim, c4, params.dim);
        for (var e = 0u; e < 4u; e = e + 1u) { sum = sum + a[e] * b[e]; }
    }
    delta[row] = sum;
}
