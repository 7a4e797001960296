// Vec4 access to one row of width d (≥ 1) of the buffer BUFFER, starting at element `start`: lanes past d
// read as zero and are never written. BUFFER's elements are of the launch's io type `IO` (f32, or f16 read
// and written through f32). The launcher (cube_wgsl.rs) instantiates this for each buffer a kernel
// lists. The read has no branch (a lane past d loads the row's last element and discards it): lavapipe
// compiles a shader with barriers as a coroutine, and its compile time grows with the shader's basic blocks.
fn read4_BUFFER(start: u32, c4: u32, d: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    for (var e = 0u; e < 4u; e = e + 1u) {
        let c = c4 * 4u + e;
        r[e] = select(0.0, f32(BUFFER[start + min(c, d - 1u)]), c < d);
    }
    return r;
}

fn write4_BUFFER(start: u32, c4: u32, d: u32, value: vec4<f32>) {
    for (var e = 0u; e < 4u; e = e + 1u) {
        let c = c4 * 4u + e;
        if (c < d) { BUFFER[start + c] = IO(value[e]); }
    }
}
