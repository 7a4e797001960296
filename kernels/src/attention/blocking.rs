//! How the two tile kernels (forward.wgsl, backward_one_pass.wgsl) divide a workgroup's rows among its
//! invocations, by head width, and how that blocking gives way where the device's workgroup memory is short.

use super::group_mask::TILE;

/// How a tile kernel's workgroup divides its own side's rows (queries in the forward, keys in the backward):
/// `invocations` (dividing TILE) own `rows` each, so each element read from workgroup memory serves `rows`
/// products; the workgroup's rows (`own`) span one or more whole tiles. `buffers`: the other side's tiles
/// staged at a time, 2 or 1 (tiles.wgsl).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Blocking {
    pub(super) rows: u32,
    pub(super) invocations: u32,
    pub(super) buffers: u32,
}

/// The two tile kernels, whose workgroup memory beyond tiles.wgsl's differs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum TileKernel {
    Forward,
    Backward,
}

impl TileKernel {
    /// The kernel's preferred blocking at `head_dim` ([`forward_blocking`], [`backward_blocking`]).
    pub(super) fn preferred(self, head_dim: usize) -> Blocking {
        match self {
            TileKernel::Forward => forward_blocking(head_dim),
            TileKernel::Backward => backward_blocking(head_dim),
        }
    }
}

impl Blocking {
    pub(super) fn own(self) -> usize {
        (self.rows * self.invocations) as usize
    }

    /// The bytes of workgroup memory `kernel` declares with this blocking at `lanes` vec4s a row:
    /// tiles.wgsl's A and B tiles (vec4 of f32) and their groups (u32), plus forward.wgsl's scores (one f32
    /// per own row and tile token) or backward_one_pass.wgsl's ds tiles (as many per buffer).
    pub(super) fn workgroup_bytes(self, kernel: TileKernel, lanes: u32) -> usize {
        let (buffers, lanes, own) = (self.buffers as usize, lanes as usize, self.own());
        let tiles = 2 * buffers * TILE * lanes * 16 + buffers * TILE * 4;
        let scores = own * TILE * 4;
        tiles
            + match kernel {
                TileKernel::Forward => scores,
                TileKernel::Backward => buffers * scores,
            }
    }

    /// This blocking, then the ones it gives way to where workgroup memory is short, each smaller than the
    /// one before: one tile buffer instead of two (the same arithmetic, so the same bits), then half the rows
    /// per invocation, as long as the workgroup's rows still span a whole tile.
    fn smaller(self) -> impl Iterator<Item = Blocking> {
        std::iter::successors(Some(self), |b| {
            if b.buffers > 1 {
                Some(Blocking { buffers: 1, ..*b })
            } else if b.rows > 1 && b.own() / 2 >= TILE {
                Some(Blocking {
                    rows: b.rows / 2,
                    ..*b
                })
            } else {
                None
            }
        })
    }

    /// The first of [`Blocking::smaller`] whose workgroup memory fits `limit` bytes, or (`Err`) the bytes
    /// the smallest needs.
    pub(super) fn fitting(
        self,
        kernel: TileKernel,
        lanes: u32,
        limit: usize,
    ) -> Result<Blocking, usize> {
        let bytes = |b: &Blocking| b.workgroup_bytes(kernel, lanes);
        match self.smaller().find(|b| bytes(b) <= limit) {
            Some(fits) => Ok(fits),
            None => Err(self.smaller().last().map_or(0, |b| bytes(&b))),
        }
    }

    /// The one-pass backward's dq sums split a row's `lanes` vec4 columns among the invocations: this many
    /// each, so a partial row is `dq_columns · invocations` vec4s (backward_one_pass.wgsl).
    pub(super) fn dq_columns(self, lanes: u32) -> u32 {
        lanes.div_ceil(self.invocations)
    }
}

/// The forward's preferred blocking by head width (`Blocking::fitting` gives way from it where the device has
/// less workgroup memory). lavapipe runs 8 invocations side by side (its 8-wide vectors), so 8 invocations
/// keep them all busy, and it reads workgroup memory one element of one invocation at a time, so the more
/// rows each key element read serves the better: 8 rows up to D = 64 (about 15 s more to compile at D = 64
/// than 4 rows, and faster, against Burn in the same run), 4 above, the same registers per invocation
/// (q and acc: 8 × 16 or 4 × 32 vec4). Mesa 22.3's LLVM schedules the unrolled row loops' large blocks in
/// time that grows steeply with their size, which is what bounds the rows (README, "Trainer kernels").
fn forward_blocking(head_dim: usize) -> Blocking {
    let rows = if head_dim <= 64 { 8 } else { 4 };
    Blocking {
        rows,
        invocations: 8,
        buffers: 2,
    }
}

/// The one-pass backward's preferred blocking by head width (as the forward's): each key row's k, v and
/// dk/dv sums stay in registers. Up to D = 64, 8 rows for each of 8 invocations: each query element read
/// from workgroup memory serves 8 keys, which made the fused fwd+bwd 1.1–1.5× faster than 4 rows at
/// S = 1024, D = 64 (two runs), for about 85 s of compiling at D = 64 on the older host (once per machine:
/// Mesa caches the shader on disk). Wider heads: 4 rows for each of 16 invocations, the same registers per
/// invocation (k, v, dk, dv: 8 × 16 or 4 × 32 vec4); with 4 forward rows, 2.1–2.2× faster at S = 1024,
/// D = 128 than 1 row here and 2 forward rows, for 19 s more of compiling (README, "Trainer kernels").
fn backward_blocking(head_dim: usize) -> Blocking {
    if head_dim <= 64 {
        Blocking {
            rows: 8,
            invocations: 8,
            buffers: 2,
        }
    } else {
        Blocking {
            rows: 4,
            invocations: TILE as u32,
            buffers: 2,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::cube_launch::{tile_constants, BACKWARD_ONE_PASS, FORWARD};
    use crate::attention::MAX_DIM;
    use crate::cube_wgsl::{source_text, IoElement, RowIo};

    /// The bytes of workgroup memory a WGSL source declares, as naga (wgpu's shader compiler) lays it out.
    fn declared_workgroup_bytes(source: &str) -> usize {
        let module = naga::front::wgsl::parse_str(source)
            .unwrap_or_else(|e| panic!("the kernel does not parse: {}", e.emit_to_string(source)));
        module
            .global_variables
            .iter()
            .filter(|(_, var)| var.space == naga::AddressSpace::WorkGroup)
            .map(|(_, var)| module.types[var.ty].inner.size(module.to_ctx()) as usize)
            .sum()
    }

    /// Every blocking either kernel can be given, at widths that block their rows differently.
    fn cases() -> Vec<(TileKernel, usize, Blocking)> {
        let mut cases = Vec::new();
        for d in [1, 4, 13, 64, 68, 128] {
            for kernel in [TileKernel::Forward, TileKernel::Backward] {
                cases.extend(kernel.preferred(d).smaller().map(|b| (kernel, d, b)));
            }
        }
        cases
    }

    #[test]
    fn the_host_counts_the_workgroup_memory_the_kernels_declare() {
        let io = RowIo {
            element: IoElement::F32,
            vec4: false,
        };
        for (kernel, d, blocking) in cases() {
            for split_walk in [false, true] {
                let wgsl = match kernel {
                    TileKernel::Forward => FORWARD,
                    TileKernel::Backward => BACKWARD_ONE_PASS,
                };
                let source = source_text(wgsl, tile_constants(d, blocking, split_walk), io);
                assert_eq!(
                    blocking.workgroup_bytes(kernel, d.div_ceil(4) as u32),
                    declared_workgroup_bytes(&source),
                    "{kernel:?} at D = {d} with {blocking:?}"
                );
            }
        }
    }

    #[test]
    fn each_smaller_blocking_needs_less_and_still_covers_a_tile() {
        for (kernel, d, _) in cases() {
            let lanes = d.div_ceil(4) as u32;
            let preferred = kernel.preferred(d);
            let chain: Vec<Blocking> = preferred.smaller().collect();
            assert_eq!(chain[0], preferred);
            for pair in chain.windows(2) {
                assert!(
                    pair[1].workgroup_bytes(kernel, lanes) < pair[0].workgroup_bytes(kernel, lanes)
                );
            }
            for b in &chain {
                assert!(b.own() >= TILE && b.own() % TILE == 0, "{b:?}");
                assert_eq!(TILE % b.invocations as usize, 0, "{b:?}");
            }
        }
    }

    /// What the blocking promises on real devices' limits (Vulkan's maxComputeSharedMemorySize): NVIDIA's
    /// 48 KiB holds the preferred blocking at every width, 32 KiB (lavapipe, Apple) at every width up to
    /// 64 and some blocking up to 128, and WebGPU's guaranteed 16 KiB every width up to 116.
    #[test]
    fn the_kernels_fit_the_workgroup_memory_of_real_devices() {
        for d in 1..=MAX_DIM {
            let lanes = d.div_ceil(4) as u32;
            for kernel in [TileKernel::Forward, TileKernel::Backward] {
                let preferred = kernel.preferred(d);
                let on = |limit| preferred.fitting(kernel, lanes, limit);
                assert_eq!(on(48 << 10), Ok(preferred), "{kernel:?} at D = {d}, 48 KiB");
                assert!(on(32 << 10).is_ok(), "{kernel:?} at D = {d}, 32 KiB");
                if d <= 64 {
                    assert_eq!(on(32 << 10), Ok(preferred), "{kernel:?} at D = {d}, 32 KiB");
                }
                if d <= 116 {
                    assert!(on(16 << 10).is_ok(), "{kernel:?} at D = {d}, 16 KiB");
                }
            }
        }
        let needed = TileKernel::Forward
            .preferred(117)
            .fitting(TileKernel::Forward, 117_u32.div_ceil(4), 16 << 10)
            .expect_err("D = 117 does not fit 16 KiB");
        assert!(needed > 16 << 10);
    }
}
