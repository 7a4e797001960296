// Shared by the masked-attention kernels (forward, row_delta, backward_one_pass, backward_dq_sum); each kernel's
// source is this file + (for the tile kernels) tiles.wgsl + its own file, which declares exactly the bindings
// it uses, numbered from 0 in order (the pipeline layout is derived from the shader). Every binding is
// read_write, inputs too: cubecl sub-allocates tensors from shared buffers, and wgpu tracks usage per buffer,
// so a read-only and a writable slice of one buffer in the same dispatch would conflict.
//
// q, k, v, out, dout: [BH, S, D] of the launch's io type IO (f32, or f16 read and written through f32
// conversions: all arithmetic is f32); dq, dk, dv are of the same type; lse and delta: [BH, S] f32.
// A token's group is group_of[token]; query i may attend to key j when allowed[g(i) * G + g(j)] != 0.
// tile_class[qt * tiles + kt] classifies each 16 × 16 tile of the score matrix on the host:
// 0 = no allowed pair (skipped: neither loaded nor computed), 1 = all pairs allowed (no per-element test),
// 2 = mixed (per-element test). A forward workgroup handles one or more query tiles of one (batch, head), a
// backward workgroup a chunk of its key tiles; each invocation (or group of PARTS invocations sharing the
// head dimension: tiles.wgsl) owns ROWS of the tile's rows (attention/blocking.rs picks the blocking by head
// width, kind of device and the device's workgroup memory), so each element read from workgroup memory
// serves that many products.

const TILE: u32 = 16u;
// Rows are handled as vec4 lanes; a width that is not a multiple of 4 is zero-padded in registers and
// workgroup memory, never read or written past D. The launcher fills {{dim}} = D (tiles.wgsl), {{lanes}} =
// ceil(D / 4) (one cached pipeline per width) and {{tile_vec4s}} = BUFFERS · TILE · TILE_LANES (tiles.wgsl).
// Every loop over a row's lanes has a compile-time trip count, so the shader compiler unrolls it and keeps
// the per-invocation row arrays in registers; with run-time bounds they were private arrays indexed at run
// time, which lavapipe keeps in memory (half the speed, against Burn's attention in the same run, at
// S = 1024, D = 64). No private array is indexed by a tile's token (see forward.wgsl's scores), and the
// per-element steps have no branches: lavapipe compiles every compute shader as an LLVM coroutine, and
// building its frame takes time that grows steeply with both. So does LLVM's instruction scheduling with the
// size of the unrolled blocks, which is what limits the rows per invocation at wide heads (README, "Trainer
// kernels").
const LANES: u32 = {{lanes}}u;
const NEG_INF: f32 = -3.0e38;

// Read from a storage buffer (the runtime binds storage buffers only), so the layout is plain u32/f32.
struct Params {
    seq: u32,
    dim: u32,
    tiles: u32,
    groups: u32,
    scale: f32,
    rows: u32,        // BH * S, for the delta kernel
    row_items: u32,   // dispatch stride of the delta kernel
    chunks: u32,      // key-tile chunks of the one-pass backward (its dq partials)
    span_pass: u32,   // which span of each chunk this one-pass backward dispatch takes
    walk_first: u32,  // the first tile of the other side (keys in the forward, queries in the backward) …
    walk_end: u32,    // … and the end of the range this tile-kernel dispatch walks (tiles.wgsl)
}
