// Vec4 access to one row of width d of the buffer BUFFER, starting at element `start`: lanes past d read as
// zero and are never written. The launcher (cube_wgsl.rs) instantiates this for each buffer a kernel lists.
fn read4_BUFFER(start: u32, c4: u32, d: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    for (var e = 0u; e < 4u; e = e + 1u) {
        let c = c4 * 4u + e;
        if (c < d) { r[e] = BUFFER[start + c]; }
    }
    return r;
}

fn write4_BUFFER(start: u32, c4: u32, d: u32, value: vec4<f32>) {
    for (var e = 0u; e < 4u; e = e + 1u) {
        let c = c4 * 4u + e;
        if (c < d) { BUFFER[start + c] = value[e]; }
    }
}
