//! How the two tile kernels (forward.wgsl, backward_one_pass.wgsl) divide a workgroup's rows among its
//! invocations, by head width and kind of device, and how that blocking gives way where the device's
//! workgroup memory is short.

use super::group_mask::TILE;

/// How a tile kernel's workgroup divides its own side's rows (queries in the forward, keys in the backward):
/// groups of `parts` invocations (a power of two) own `rows` rows each, every invocation of a group a
/// `1/parts` share of each row's head dimension, so each element read from workgroup memory serves `rows`
/// products; the workgroup's rows (`own`) span one or more whole tiles. `buffers`: the other side's tiles
/// staged at a time, 2 or 1 (tiles.wgsl). `subgroups`: the kernel's source uses subgroup operations, so a
/// group adds its partial dot products with them rather than through workgroup memory (reduce_*.wgsl).
/// `broadcast` (with `subgroups`): each subgroup of [`BROADCAST_WIDTH`] invocations reads a staged row once,
/// a share per lane, and broadcasts it (tiles.wgsl's BROADCAST; [`Blocking::broadcasting`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Blocking {
    pub(super) rows: u32,
    pub(super) invocations: u32,
    pub(super) parts: u32,
    pub(super) buffers: u32,
    pub(super) subgroups: bool,
    pub(super) broadcast: bool,
}

/// The subgroup width tiles.wgsl's broadcasts are written for: lavapipe's with 256-bit vectors.
pub(super) const BROADCAST_WIDTH: u32 = 8;

/// Which family of blockings the wgpu kernels take ([`crate::attention::AttentionLayout::with_blocking`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum TileBlocking {
    /// [`TileBlocking::SplitHeads`] on a GPU (with subgroups where cubecl found them, its plane feature),
    /// [`TileBlocking::ManyRows`] on a CPU adapter (lavapipe; with subgroups on Vulkan's).
    #[default]
    Auto,
    /// Few invocations, each holding 8 rows: whole rows up to D = 64, and above it half rows, the two
    /// halves added with a subgroup shuffle where `subgroups` (without, 4 whole rows). For lavapipe, which
    /// runs a workgroup's invocations side by side in one CPU thread, keeps "registers" in memory at little
    /// cost and pays for every workgroup-memory read in every invocation, so the more rows a read serves the
    /// better, up to what LLVM compiles in reasonable time. With `subgroups`, where the adapter's subgroups
    /// are 8 wide (lavapipe's), each subgroup also reads a staged row once, a share per lane, and hands it
    /// to every lane by subgroup broadcasts (`Blocking::broadcasting` in attention/blocking.rs), at every
    /// width.
    ManyRows { subgroups: bool },
    /// 64 invocations in groups that split each row's head dimension (about 4 vec4s each), 2 rows a group:
    /// for GPUs, whose invocations have few registers each. `subgroups`: add the groups' partial dot
    /// products with subgroup shuffles (the adapter must have wgpu's `SUBGROUP`, at least as wide as a
    /// group) instead of through workgroup memory. Untimed on a GPU so far (README, "Trainer kernels").
    SplitHeads { subgroups: bool },
}

/// The two tile kernels, whose workgroup memory beyond tiles.wgsl's differs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum TileKernel {
    Forward,
    Backward,
}

impl TileKernel {
    /// The kernel's preferred blocking of `family` at `head_dim` ([`many_rows_blocking`],
    /// [`split_heads_blocking`]). The launcher resolves `Auto` by device first; here it is taken as whole
    /// rows, the blocking every device runs.
    pub(super) fn preferred(self, family: TileBlocking, head_dim: usize) -> Blocking {
        match family {
            TileBlocking::SplitHeads { subgroups } => split_heads_blocking(head_dim, subgroups),
            TileBlocking::ManyRows { subgroups } => many_rows_blocking(self, head_dim, subgroups),
            TileBlocking::Auto => many_rows_blocking(self, head_dim, false),
        }
    }
}

impl Blocking {
    /// This blocking reading its staged rows by subgroup broadcasts, where every subgroup of the device is
    /// [`BROADCAST_WIDTH`] wide (`subgroup_widths`: the narrowest and widest it reports) and the workgroup
    /// is whole subgroups; itself elsewhere. The results' bits do not change, only how rows are loaded.
    pub(super) fn broadcasting(self, subgroup_widths: (u32, u32)) -> Blocking {
        let fits = subgroup_widths == (BROADCAST_WIDTH, BROADCAST_WIDTH)
            && self.invocations.is_multiple_of(BROADCAST_WIDTH);
        if fits {
            Blocking {
                subgroups: true,
                broadcast: true,
                ..self
            }
        } else {
            self
        }
    }

    pub(super) fn own(self) -> usize {
        (self.rows * self.invocations / self.parts) as usize
    }

    /// The vec4s of a row each invocation of a group holds, and a staged row's (padded to the parts).
    pub(super) fn part_lanes(self, lanes: u32) -> u32 {
        lanes.div_ceil(self.parts)
    }

    pub(super) fn tile_lanes(self, lanes: u32) -> u32 {
        self.parts * self.part_lanes(lanes)
    }

    /// Whether the groups add their partials through workgroup memory (tiles.wgsl's PARTIALS_IN_WORKGROUP).
    fn partials_in_workgroup(self) -> bool {
        self.parts > 1 && !self.subgroups
    }

    /// The one-pass backward's `exchange` elements (vec2 of f32): two queries' partials per invocation and
    /// own row where the groups add them through workgroup memory, one otherwise.
    pub(super) fn exchange_len(self) -> u32 {
        if self.partials_in_workgroup() {
            2 * self.rows * self.invocations
        } else {
            1
        }
    }

    /// The bytes of workgroup memory `kernel` declares with this blocking at `lanes` vec4s a row:
    /// tiles.wgsl's A and B tiles (vec4 of f32, rows padded to the parts) and their groups (u32), plus
    /// forward.wgsl's scores (one f32 per invocation, row and tile token) or backward_one_pass.wgsl's ds
    /// tiles (one f32 per own row and tile token, per buffer) and exchange.
    pub(super) fn workgroup_bytes(self, kernel: TileKernel, lanes: u32) -> usize {
        let (buffers, own) = (self.buffers as usize, self.own());
        let tile_lanes = self.tile_lanes(lanes) as usize;
        let tiles = 2 * buffers * TILE * tile_lanes * 16 + buffers * TILE * 4;
        tiles
            + match kernel {
                TileKernel::Forward => (self.rows * self.invocations) as usize * TILE * 4,
                TileKernel::Backward => buffers * own * TILE * 4 + self.exchange_len() as usize * 8,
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

    /// The one-pass backward's dq sums split a query tile's rows into this many groups (1, 2 or 4): as many
    /// as keep at least one invocation per vec4 column of a row (backward_one_pass.wgsl).
    pub(super) fn dq_row_groups(self, lanes: u32) -> u32 {
        [4, 2, 1]
            .into_iter()
            .find(|&groups| self.invocations / groups >= lanes)
            .unwrap_or(1)
    }

    /// … and each group's invocations split a row's `lanes` vec4 columns: this many each, so a partial row
    /// is `dq_columns · invocations / dq_row_groups` vec4s.
    pub(super) fn dq_columns(self, lanes: u32) -> u32 {
        lanes.div_ceil(self.invocations / self.dq_row_groups(lanes))
    }

    pub(super) fn dq_stride(self, lanes: u32) -> u32 {
        self.dq_columns(lanes) * (self.invocations / self.dq_row_groups(lanes))
    }
}

/// lavapipe's blocking ([`TileBlocking::ManyRows`]) by kernel and head width (`Blocking::fitting` gives way
/// from it where the device has less workgroup memory). lavapipe runs 8 invocations side by side (its 8-wide
/// vectors) and reads workgroup memory one element of one invocation at a time, so the more rows each
/// element read serves the better, up to what Mesa 22.3's LLVM compiles in reasonable time (it schedules the
/// unrolled row loops' blocks in time that grows steeply with their size; README, "Trainer kernels").
/// Up to D = 64: 8 invocations of 8 whole rows (the forward's q and output sums, the backward's k, v, dk
/// and dv: 8 × 16 vec4 each); 8 backward rows made the fused fwd+bwd 1.1–1.5× faster than 4 at S = 1024
/// (about 85 s of compiling at D = 64 on the older host, once per machine: Mesa caches shaders on disk),
/// and 16 half rows (pairs) were slower (0.95× / 1.07× / 1.41× against 1.09× / 1.21× / 1.62× of Burn's
/// time, same session). Wider heads: with subgroups, 16 invocations in pairs, each of 8 half rows, the
/// same registers per invocation as at D = 64; without them (lavapipe always has them on Vulkan), 4 whole
/// rows for each of 8 invocations in the forward and 16 in the backward. With 8-wide subgroups the launcher
/// also has each subgroup share its row reads ([`Blocking::broadcasting`]): at S = 1024 that raised the
/// fused fwd+bwd's same-run ratio to Burn by 1.1–1.3× at both widths (README, "Trainer kernels").
fn many_rows_blocking(kernel: TileKernel, head_dim: usize, subgroups: bool) -> Blocking {
    let whole = |rows, invocations| Blocking {
        rows,
        invocations,
        parts: 1,
        buffers: 2,
        subgroups: false,
        broadcast: false,
    };
    if head_dim <= 64 {
        return whole(8, 8);
    }
    if subgroups {
        return Blocking {
            rows: 8,
            invocations: 16,
            parts: 2,
            buffers: 2,
            subgroups: true,
            broadcast: false,
        };
    }
    match kernel {
        TileKernel::Forward => whole(4, 8),
        TileKernel::Backward => whole(4, TILE as u32),
    }
}

/// The invocations a split-heads group has at `head_dim`: the fewest (a power of two, at most 16) that
/// leave each at most 4 vec4s of a row.
pub(super) fn split_heads_parts(head_dim: usize) -> u32 {
    let lanes = head_dim.div_ceil(4) as u32;
    lanes.div_ceil(4).next_power_of_two().min(16)
}

/// Both kernels' blocking for GPUs ([`TileBlocking::SplitHeads`]): 64 invocations (two NVIDIA warps, one
/// AMD wave), groups of [`split_heads_parts`], 2 rows per group, so an invocation holds at most 2 × 4 vec4s
/// of q and of the output sums in the forward (of k, v, dk and dv in the backward): 16 or 32 registers
/// rather than lavapipe's 512 or 1024 vec4s. A starting point chosen without a GPU to time it on; the
/// bench's `DELTAVLA_BENCH_BLOCKING` selects it on any device.
fn split_heads_blocking(head_dim: usize, subgroups: bool) -> Blocking {
    Blocking {
        rows: 2,
        invocations: 64,
        parts: split_heads_parts(head_dim),
        buffers: 2,
        subgroups,
        broadcast: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::cube_launch::{tile_constants, tile_source};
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

    const FAMILIES: [TileBlocking; 4] = [
        TileBlocking::ManyRows { subgroups: false },
        TileBlocking::ManyRows { subgroups: true },
        TileBlocking::SplitHeads { subgroups: false },
        TileBlocking::SplitHeads { subgroups: true },
    ];

    /// Every blocking either kernel can be given, at widths that block their rows differently.
    fn cases() -> Vec<(TileKernel, usize, Blocking)> {
        let mut cases = Vec::new();
        for d in [1, 4, 13, 20, 64, 68, 128] {
            for kernel in [TileKernel::Forward, TileKernel::Backward] {
                for family in FAMILIES {
                    let preferred = kernel.preferred(family, d);
                    let widths = (BROADCAST_WIDTH, BROADCAST_WIDTH);
                    for blocking in [preferred, preferred.broadcasting(widths)] {
                        cases.extend(blocking.smaller().map(|b| (kernel, d, b)));
                    }
                }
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
                let wgsl = tile_source(kernel, blocking);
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
            for family in FAMILIES {
                let chain: Vec<Blocking> = kernel.preferred(family, d).smaller().collect();
                for pair in chain.windows(2) {
                    assert!(
                        pair[1].workgroup_bytes(kernel, lanes)
                            < pair[0].workgroup_bytes(kernel, lanes)
                    );
                }
                for b in &chain {
                    assert!(b.own() >= TILE && b.own() % TILE == 0, "{b:?}");
                    assert!(
                        b.parts.is_power_of_two() && b.invocations % b.parts == 0,
                        "{b:?}"
                    );
                    assert!(b.invocations.is_power_of_two(), "{b:?}");
                    assert!(b.part_lanes(lanes) <= lanes.max(1), "{b:?}");
                }
            }
        }
    }

    /// The dq sums' groups of query rows are whole vec4s of ds (TILE / groups a multiple of 4), and every
    /// vec4 column of a row has an invocation in each group.
    #[test]
    fn the_dq_sums_cover_every_row_and_column_once() {
        for (kernel, d, b) in cases() {
            if kernel != TileKernel::Backward {
                continue;
            }
            let lanes = d.div_ceil(4) as u32;
            let groups = b.dq_row_groups(lanes);
            assert!((TILE as u32 / groups).is_multiple_of(4), "{b:?} at D = {d}");
            assert!(b.dq_stride(lanes) >= lanes, "{b:?} at D = {d}");
            assert_eq!(
                b.dq_stride(lanes) * groups % b.invocations,
                0,
                "{b:?} at D = {d}"
            );
        }
    }

    /// What the blocking promises on real devices' limits (Vulkan's maxComputeSharedMemorySize): NVIDIA's
    /// 48 KiB holds the preferred blocking of either family at every width, 32 KiB (lavapipe, Apple) some
    /// blocking of either at every width and lavapipe's preferred one up to 64, and WebGPU's guaranteed
    /// 16 KiB a whole-rows blocking at every width up to 116 (the launcher falls back to that family where
    /// the preferred one has no blocking that fits).
    #[test]
    fn the_kernels_fit_the_workgroup_memory_of_real_devices() {
        for d in 1..=MAX_DIM {
            let lanes = d.div_ceil(4) as u32;
            for kernel in [TileKernel::Forward, TileKernel::Backward] {
                for family in FAMILIES {
                    let preferred = kernel.preferred(family, d);
                    let on = |limit| preferred.fitting(kernel, lanes, limit);
                    let case = format!("{kernel:?} {family:?} at D = {d}");
                    assert_eq!(on(48 << 10), Ok(preferred), "{case}, 48 KiB");
                    assert!(on(32 << 10).is_ok(), "{case}, 32 KiB");
                    let many_rows = matches!(family, TileBlocking::ManyRows { .. });
                    if d <= 64 && many_rows {
                        assert_eq!(on(32 << 10), Ok(preferred), "{case}, 32 KiB");
                    }
                    if d <= 116 && family == (TileBlocking::ManyRows { subgroups: false }) {
                        assert!(on(16 << 10).is_ok(), "{case}, 16 KiB");
                    }
                }
            }
        }
        let needed = TileKernel::Forward
            .preferred(TileBlocking::ManyRows { subgroups: false }, 117)
            .fitting(TileKernel::Forward, 117_u32.div_ceil(4), 16 << 10)
            .expect_err("D = 117 does not fit 16 KiB");
        assert!(needed > 16 << 10);
    }
}
