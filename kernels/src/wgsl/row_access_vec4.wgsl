// row_access.wgsl for buffers of vec4 rows (`ROW` = vec4<IO>): the row width d and every row start are
// multiples of 4 (the launcher checks), so a row's lane c4 is one element of the buffer, read or written in
// one access. lavapipe pays for a storage access per element and invocation, so this is a quarter of the
// scalar version's cost; `d` is unused here and kept for the same signature.
fn read4_BUFFER(start: u32, c4: u32, d: u32) -> vec4<f32> {
    return vec4<f32>(BUFFER[start / 4u + c4]);
}

fn write4_BUFFER(start: u32, c4: u32, d: u32, value: vec4<f32>) {
    BUFFER[start / 4u + c4] = ROW(value);
}
