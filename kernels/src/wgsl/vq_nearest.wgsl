// VQ nearest code: for each row z_i, the code e_k minimising ||z_i||² − 2 z_i·e_k + ||e_k||² (ties: lowest k),
// the quantised row e_k and its squared error ||z_i − e_k||². Several independent problems (groups: LWVQ's
// modalities) in one dispatch: group g's rows g·N.. are matched against its codes g·K.. only, each
// workgroup's rows lie in one group, and indices are within the group's codebook. The codebook is streamed through workgroup
// memory 32 codes at a time, so any K works; D ≤ 128. Bindings are all read_write (see
// masked_attention/common.wgsl: cubecl's tensors share buffers) and numbered in launch order.
// D4 = ⌈D / 4⌉ is a compile-time constant of each launch (cube_launch.rs): the row and the dot-product loops
// have a fixed trip count, so the compiler can unroll them and keep the row in registers, instead of a
// 32-vec4 private array indexed at run time.

const ROWS: u32 = 64u;       // invocations per workgroup
const CHUNK: u32 = 32u;
const D4: u32 = {{d4}}u;      // rows are handled as vec4 lanes, zero-padded past D
const R: u32 = {{rows_per_invocation}}u;
// Whether the caller wants every distance (a compile-time constant: one pipeline each way, so the usual
// launch has no store in its inner loop).
const WRITE_DISTANCES: bool = {{write_distances}}u != 0u;

struct Params {
    rows: u32,             // N: rows per group
    codes: u32,            // K: codes per group
    dim: u32,
    row_items: u32,
    groups: u32,
    group_workgroups: u32, // workgroups per group: ceil(N / (ROWS · R))
    code_first: u32,       // the codes this dispatch walks: code_first … code_end − 1 of every group
    code_end: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<storage, read_write> params: Params;
@group(0) @binding(1) var<storage, read_write> z: array<f32>;
@group(0) @binding(2) var<storage, read_write> codebook: array<f32>;
@group(0) @binding(3) var<storage, read_write> indices: array<u32>;
@group(0) @binding(4) var<storage, read_write> quantized: array<f32>;
@group(0) @binding(5) var<storage, read_write> sq_error: array<f32>;
@group(0) @binding(6) var<storage, read_write> distances: array<f32>;
// Each row's best code so far and its distance (as bits) between the dispatches of a split walk over the
// codes: lavapipe ends all of an invocation's loops once they have run 65,535 iterations together, silently
// (about one per code here: K = 100,000 returned codes from the first 64k), so the host splits a large
// codebook over dispatches (cube_launch.rs). Exact, so the split changes no bit. One element when there is
// one dispatch.
@group(0) @binding(7) var<storage, read_write> carry: array<vec2<u32>>;

// The chunk's codes transposed, [component][code / 4] (D4 · 4 × CHUNK / 4 vec4s), so one vec4 holds one
// component of four codes: a row's dot products with four codes accumulate as one vec4, with no sums
// across a vec4's lanes, and their distances are one vec4 too (on lavapipe at N = 65,536, K = 512, D = 32:
// 186–204 ms against 238–268 ms with one code per step, three runs each in one session). Codes past the
// walk's end are zero with norm 3.4e38, so they never beat a real code (distances start at 3.0e38 and
// ties keep the first).
var<workgroup> chunk: array<vec4<f32>, {{chunk_vec4s}}>;
var<workgroup> chunk_norm: array<vec4<f32>, 8>;

fn lane_sum(x: vec4<f32>) -> f32 {
    return (x.x + x.y) + (x.z + x.w);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    // Each invocation owns R consecutive rows of its workgroup's group: every code read from workgroup
    // memory serves R dot products. A workgroup past the last group (grid padding) computes nothing; it
    // still takes part in the barriers, which every invocation reaches.
    let workgroup = (gid.x + gid.y * params.row_items) / ROWS;
    let group = min(workgroup / params.group_workgroups, params.groups - 1u);
    let first = ((workgroup % params.group_workgroups) * ROWS + lid) * R;
    let any_valid = first < params.rows && workgroup / params.group_workgroups < params.groups;
    let row_base = group * params.rows;
    let code_base = group * params.codes;
    let d = params.dim;
    // Read once: inside the loops every use would reload it from the storage buffer (the compiler cannot
    // keep a read_write buffer's value across the loops' stores), and lavapipe reads a storage buffer one
    // invocation at a time.
    let row_count = params.rows;
    let code_count = params.codes;
    var zrows: array<array<vec4<f32>, D4>, R>;
    var z_norms: array<f32, R>;
    var bests: array<u32, R>;
    var best_distances: array<f32, R>;
    for (var r = 0u; r < R; r = r + 1u) {
        let row = row_base + min(first + r, row_count - 1u);
        var z_norm4 = vec4<f32>(0.0);
        for (var c4 = 0u; c4 < D4; c4 = c4 + 1u) {
            zrows[r][c4] = read4_z(row * d, c4, d);
            z_norm4 = z_norm4 + zrows[r][c4] * zrows[r][c4];
        }
        z_norms[r] = lane_sum(z_norm4);
        bests[r] = 0u;
        best_distances[r] = 3.0e38;
    }
    let code_first = params.code_first;
    let code_end = min(params.code_end, code_count);
    let resuming = code_first > 0u;
    let finishing = code_end >= code_count;
    if (resuming && any_valid) {
        for (var r = 0u; r < R; r = r + 1u) {
            let state = carry[row_base + min(first + r, row_count - 1u)];
            bests[r] = state.x;
            best_distances[r] = bitcast<f32>(state.y);
        }
    }
    for (var start = code_first; start < code_end; start = start + CHUNK) {
        // Cooperative load of codes start..start+CHUNK (two codes per invocation at most).
        for (var slot = lid; slot < CHUNK; slot = slot + ROWS) {
            let code = start + slot;
            let inside = code < code_end;
            let at = (code_base + min(code, code_end - 1u)) * d;
            var norm4 = vec4<f32>(0.0);
            for (var c4 = 0u; c4 < D4; c4 = c4 + 1u) {
                let value = select(vec4<f32>(0.0), read4_codebook(at, c4, d), inside);
                for (var e = 0u; e < 4u; e = e + 1u) {
                    chunk[((c4 * 4u + e) * CHUNK + slot) / 4u][slot % 4u] = value[e];
                }
                norm4 = norm4 + value * value;
            }
            chunk_norm[slot / 4u][slot % 4u] = select(3.4e38, lane_sum(norm4), inside);
        }
        workgroupBarrier();
        // The chunk's groups of four codes that hold a real one (the last chunk may be short: K = 8 has one).
        let quads = (min(CHUNK, code_end - start) + 3u) / 4u;
        if (any_valid) {
            for (var slot4 = 0u; slot4 < quads; slot4 = slot4 + 1u) {
                var dots: array<vec4<f32>, R>;
                for (var r = 0u; r < R; r = r + 1u) { dots[r] = vec4<f32>(0.0); }
                for (var c4 = 0u; c4 < D4; c4 = c4 + 1u) {
                    for (var e = 0u; e < 4u; e = e + 1u) {
                        let codes4 = chunk[(c4 * 4u + e) * (CHUNK / 4u) + slot4];
                        for (var r = 0u; r < R; r = r + 1u) {
                            dots[r] = dots[r] + zrows[r][c4][e] * codes4;
                        }
                    }
                }
                let norms4 = chunk_norm[slot4];
                for (var r = 0u; r < R; r = r + 1u) {
                    let i = first + r;
                    let distance4 = (vec4<f32>(z_norms[r]) - 2.0 * dots[r]) + norms4;
                    for (var e = 0u; e < 4u; e = e + 1u) {
                        let code = start + slot4 * 4u + e;
                        if (WRITE_DISTANCES && i < row_count && code < code_end) {
                            distances[(row_base + i) * code_count + code] = distance4[e];
                        }
                        // Strictly smaller: the lowest index wins ties.
                        if (distance4[e] < best_distances[r]) {
                            best_distances[r] = distance4[e];
                            bests[r] = code;
                        }
                    }
                }
            }
        }
        workgroupBarrier();
    }
    if (!finishing) {
        for (var r = 0u; r < R; r = r + 1u) {
            if (any_valid && first + r < row_count) {
                carry[row_base + first + r] = vec2<u32>(bests[r], bitcast<u32>(best_distances[r]));
            }
        }
        return;
    }
    for (var r = 0u; r < R; r = r + 1u) {
        let i = row_base + first + r;
        if (any_valid && first + r < row_count) {
            let best = bests[r];
            indices[i] = best;
            var error4 = vec4<f32>(0.0);
            for (var c4 = 0u; c4 < D4; c4 = c4 + 1u) {
                let e = read4_codebook((code_base + best) * d, c4, d);
                write4_quantized(i * d, c4, d, e);
                let diff = zrows[r][c4] - e;
                error4 = error4 + diff * diff;
            }
            sq_error[i] = lane_sum(error4);
        }
    }
}
