//! The fused attention on Burn's cubecl backend: launches `wgsl/masked_attention/*.wgsl` on the tensors'
//! own buffers (no host round trip). Forward: one kernel; backward: row deltas, then one pass over the score
//! tiles for dk, dv and per-chunk dq partials, then the partials' sum. f32 or
//! f16 tensors (the kernels' io type; their arithmetic is f32 either way); lse and the row deltas are f32.

use burn::backend::wgpu::{CubeBackend, CubeTensor};
use burn::backend::{tensor::FloatTensor, TensorMetadata};
use burn::cubecl::client::Client;
use burn::cubecl::server::Handle;

use super::blocking::{split_heads_parts, Blocking, TileBlocking, TileKernel};
use super::fused_op::{AttentionLayout, FusedAttentionBackend};
use super::group_mask::TILE;
use crate::cube_wgsl::{
    bindable, bindable_as, empty_as, empty_f32, grid_for_items, launch_with_rows, upload,
    Constants, IoElement, RowIo, WgslKernel, MAX_WORKGROUPS,
};

const COMMON: &str = include_str!("../wgsl/masked_attention/common.wgsl");
const TILES: &str = include_str!("../wgsl/masked_attention/tiles.wgsl");
const REDUCE_WORKGROUP: &str = include_str!("../wgsl/masked_attention/reduce_workgroup.wgsl");
const REDUCE_SUBGROUP: &str = include_str!("../wgsl/masked_attention/reduce_subgroup.wgsl");

/// A tile kernel: common.wgsl + tiles.wgsl + how its groups add partials + its own file. The subgroup
/// variant is a source of its own (subgroup operations do not validate on a device without them).
macro_rules! tile_kernel {
    ($name:literal, $reduce:expr, $file:literal, $row_buffers:expr) => {
        WgslKernel {
            name: concat!("masked_attention.", $name),
            parts: &[
                COMMON,
                TILES,
                $reduce,
                include_str!(concat!("../wgsl/masked_attention/", $file)),
            ],
            row_buffers: $row_buffers,
            workgroup: TILE as u32,
        }
    };
}

const FORWARD_ROWS: &[&str] = &["q", "k", "v", "out"];
const BACKWARD_ROWS: &[&str] = &["q", "k", "v", "dout", "dk", "dv"];
const FORWARD: WgslKernel = tile_kernel!("forward", REDUCE_WORKGROUP, "forward.wgsl", FORWARD_ROWS);
const FORWARD_SUBGROUPS: WgslKernel = tile_kernel!(
    "forward.subgroups",
    REDUCE_SUBGROUP,
    "forward.wgsl",
    FORWARD_ROWS
);
const BACKWARD_ONE_PASS: WgslKernel = tile_kernel!(
    "backward_one_pass",
    REDUCE_WORKGROUP,
    "backward_one_pass.wgsl",
    BACKWARD_ROWS
);
const BACKWARD_ONE_PASS_SUBGROUPS: WgslKernel = tile_kernel!(
    "backward_one_pass.subgroups",
    REDUCE_SUBGROUP,
    "backward_one_pass.wgsl",
    BACKWARD_ROWS
);

/// The source `kernel` compiles from with `blocking` (broadcasts need the subgroup one).
pub(super) fn tile_source(kernel: TileKernel, blocking: Blocking) -> WgslKernel {
    assert!(
        blocking.subgroups || !blocking.broadcast,
        "masked attention: {blocking:?} broadcasts without subgroups"
    );
    match (kernel, blocking.subgroups) {
        (TileKernel::Forward, false) => FORWARD,
        (TileKernel::Forward, true) => FORWARD_SUBGROUPS,
        (TileKernel::Backward, false) => BACKWARD_ONE_PASS,
        (TileKernel::Backward, true) => BACKWARD_ONE_PASS_SUBGROUPS,
    }
}

/// The family `layout` asks for on `client`'s device, `Auto` resolved: split heads on a GPU (a device that
/// is a card, as cubecl reports it), with subgroups where cubecl found them (its plane feature, which it
/// sets for GPUs only) at least as wide as a group at `head_dim`; many rows on a CPU adapter, with subgroups
/// on one cubecl drives through Vulkan (its SPIR-V compiler: lavapipe, whose 8-wide subgroups wgpu enables;
/// cubecl's plane feature leaves CPU adapters out whatever they have) and without them elsewhere (GL).
fn family(client: &Client, layout: &AttentionLayout, head_dim: usize) -> TileBlocking {
    if layout.blocking() != TileBlocking::Auto {
        return layout.blocking();
    }
    let properties = client.properties();
    if properties.identity.physical.is_none() {
        let vulkan = properties.identity.fingerprint.starts_with("spirv");
        return TileBlocking::ManyRows {
            subgroups: vulkan && properties.hardware.plane_size_min >= 2,
        };
    }
    let subgroups = properties
        .features
        .plane
        .contains(burn::cubecl::features::Plane::Ops)
        && properties.hardware.plane_size_min >= split_heads_parts(head_dim);
    TileBlocking::SplitHeads { subgroups }
}
const BACKWARD_DQ_SUM: WgslKernel = WgslKernel {
    name: "masked_attention.backward_dq_sum",
    parts: &[
        COMMON,
        include_str!("../wgsl/masked_attention/backward_dq_sum.wgsl"),
    ],
    row_buffers: &["dq"],
    workgroup: 64,
};
const ROW_DELTA: WgslKernel = WgslKernel {
    name: "masked_attention.row_delta",
    parts: &[
        COMMON,
        include_str!("../wgsl/masked_attention/row_delta.wgsl"),
    ],
    row_buffers: &["dout", "out"],
    workgroup: 64,
};

/// `Params` of common.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    seq: u32,
    dim: u32,
    tiles: u32,
    groups: u32,
    scale: f32,
    rows: u32,
    row_items: u32,
    chunks: u32,
    span_pass: u32,
    walk_first: u32,
    walk_end: u32,
}

/// The layout's mask on one device, uploaded once (`AttentionLayout::device_cached`).
#[derive(Clone)]
struct MaskBuffers {
    group_of: Handle,
    allowed: Handle,
    tile_class: Handle,
}

/// Everything the kernels read besides the tensors: parameters and the mask buffers.
struct Setup {
    params: Handle,
    /// The forward's params, one per dispatch (its walk over the key tiles split by
    /// `AttentionLayout::tiles_per_dispatch`).
    forward_passes: Vec<Handle>,
    /// The one-pass backward's params, one per dispatch: for each span of the chunks (`span_pass` 0, 1, …),
    /// the walk over the query tiles split as the forward's.
    backward_passes: Vec<Handle>,
    /// Whether a walk is split, so the kernels need a real `carry` buffer (tiles.wgsl).
    split_walk: bool,
    mask: MaskBuffers,
    /// How the forward's and the backward's workgroups divide their rows (by head width).
    forward: Blocking,
    backward: Blocking,
    /// The forward's grid: (query spans, batch·heads).
    forward_grid: [u32; 2],
    /// The one-pass backward's grid: (key-span chunks, batch·heads).
    chunk_grid: [u32; 2],
    delta_grid: [u32; 2],
    dims: [usize; 4],
    /// The head width the kernels are compiled for, and its vec4 lanes.
    constants: Constants,
    lanes: u32,
    /// The element type of q, k, v, out, dout and the gradients (f32 or f16; lse and delta are f32), read
    /// and written as vec4s when the head width allows.
    io: RowIo,
}

/// Workgroups the one-pass backward aims for across all batch·heads, and at most this many dq partials.
const BACKWARD_WORKGROUPS: usize = 64;
const MAX_BACKWARD_CHUNKS: usize = 8;

/// How many chunks the one-pass backward splits each head's key spans into: enough workgroups to keep the
/// device busy when batch·heads are few, each chunk costing one f32 dq-sized partial. A function of the
/// shape only, so the gradients' bits do not depend on the machine's thread count.
fn backward_chunks(spans: usize, batch_heads: usize) -> usize {
    BACKWARD_WORKGROUPS
        .div_ceil(batch_heads)
        .clamp(1, MAX_BACKWARD_CHUNKS)
        .min(spans)
}

fn setup(client: &Client, q: &CubeTensor, layout: &AttentionLayout, io: IoElement) -> Setup {
    let shape = q.shape();
    let dims = [shape[0], shape[1], shape[2], shape[3]];
    let [b, h, s, d] = dims;
    let lanes = d.div_ceil(4) as u32;
    let device_limit = client.properties().hardware.max_shared_memory_size;
    let limit = layout
        .workgroup_memory()
        .map_or(device_limit, |cap| cap.min(device_limit));
    // Too little workgroup memory for a head width of at most MAX_DIM is a device far below every native
    // GPU's 32 KiB (WebGPU's minimum, 16 KiB, holds D ≤ 116 with whole rows), or a cap set on the layout.
    // A family with no blocking that fits gives way to whole rows (the smallest).
    let family = family(client, layout, d);
    // Many rows with subgroups (lavapipe on Vulkan) share each staged row's loads across a subgroup where
    // the subgroups are as wide as the broadcasts are written for. GPUs broadcast a workgroup-memory read of
    // one address to a whole warp by themselves.
    let hardware = &client.properties().hardware;
    let widths = (hardware.plane_size_min, hardware.plane_size_max);
    let fit = |kernel: TileKernel| {
        let whole_rows = kernel.preferred(TileBlocking::ManyRows { subgroups: false }, d);
        let fitting = kernel
            .preferred(family, d)
            .fitting(kernel, lanes, limit)
            .or_else(|_| whole_rows.fitting(kernel, lanes, limit))
            .unwrap_or_else(|needed| {
                panic!(
                    "masked attention: the {kernel:?} kernel at head width {d} needs at least {needed} bytes \
                     of workgroup memory, and {limit} are allowed (the device's limit: {device_limit})"
                )
            });
        if family == (TileBlocking::ManyRows { subgroups: true }) {
            fitting.broadcasting(widths)
        } else {
            fitting
        }
    };
    let (forward, backward) = (fit(TileKernel::Forward), fit(TileKernel::Backward));
    let tiles = s.div_ceil(TILE);
    assert!(
        tiles <= MAX_WORKGROUPS as usize && b * h <= MAX_WORKGROUPS as usize,
        "masked attention: {tiles} tiles × {} batch·heads exceed the dispatch limit {MAX_WORKGROUPS}",
        b * h
    );
    let rows = (b * h * s) as u64;
    // The one-pass backward's key spans (`backward.own()` keys each) per batch·head.
    let spans = s.div_ceil(backward.own());
    let (delta_grid, row_items) = grid_for_items(rows, ROW_DELTA.workgroup);
    let params = Params {
        seq: s as u32,
        dim: d as u32,
        tiles: tiles as u32,
        groups: layout.mask().groups as u32,
        scale: layout.scale(),
        rows: rows as u32,
        row_items,
        chunks: backward_chunks(spans, b * h) as u32,
        span_pass: 0,
        walk_first: 0,
        walk_end: tiles as u32,
    };
    // The other side's tile ranges each dispatch walks (tiles.wgsl).
    let per_dispatch = layout.tiles_per_dispatch();
    let walks: Vec<(u32, u32)> = (0..tiles.div_ceil(per_dispatch))
        .map(|w| {
            let first = w * per_dispatch;
            (first as u32, tiles.min(first + per_dispatch) as u32)
        })
        .collect();
    let walk = |span_pass, (walk_first, walk_end)| Params {
        span_pass,
        walk_first,
        walk_end,
        ..params
    };
    let device = q.handle.service;
    let mask = layout.device_cached(device, || MaskBuffers {
        group_of: upload(client, &layout.mask().group_of),
        allowed: upload(client, layout.allowed_u32()),
        tile_class: upload(client, layout.tile_classes()),
    });
    Setup {
        params: layout.device_cached((device, dims), || upload(client, &[params])),
        forward_passes: layout.device_cached((device, dims, "forward passes"), || {
            walks
                .iter()
                .map(|&range| upload(client, &[walk(0, range)]))
                .collect::<Vec<_>>()
        }),
        backward_passes: layout.device_cached((device, dims, "backward passes"), || {
            // One span per chunk per dispatch (backward_one_pass.wgsl), each span's walk split as above.
            let span_passes = spans.div_ceil(params.chunks as usize) as u32;
            (0..span_passes)
                .flat_map(|span_pass| walks.iter().map(move |&range| (span_pass, range)))
                .map(|(span_pass, range)| upload(client, &[walk(span_pass, range)]))
                .collect::<Vec<_>>()
        }),
        split_walk: walks.len() > 1,
        mask,
        forward,
        backward,
        forward_grid: [s.div_ceil(forward.own()) as u32, (b * h) as u32],
        chunk_grid: [params.chunks, (b * h) as u32],
        delta_grid,
        dims,
        constants: vec![("dim", d as u32), ("lanes", lanes)],
        lanes,
        io: RowIo {
            element: io,
            vec4: d.is_multiple_of(4),
        },
    }
}

impl Setup {
    /// The f32 buffer a split walk carries its rows' state in, of `shape`; one vec4 when no walk is split
    /// (the kernels then never touch it, but their layout binds it).
    fn carry(&self, like: &CubeTensor, shape: &[usize]) -> CubeTensor {
        if self.split_walk {
            empty_f32(like, shape)
        } else {
            empty_f32(like, &[4])
        }
    }

    /// Launches a tile kernel: tiles.wgsl's bindings 0..6 (params, q, k, v, mask), then `own` from 7 on.
    #[allow(clippy::too_many_arguments)] // the launch's parts, each named where it is called
    fn launch_tiles(
        &self,
        client: &Client,
        params: &Handle,
        kernel: TileKernel,
        grid: [u32; 2],
        [q, k, v]: [&CubeTensor; 3],
        own: &[&Handle],
        blocking: Blocking,
    ) {
        let kernel = WgslKernel {
            workgroup: blocking.invocations,
            ..tile_source(kernel, blocking)
        };
        let constants = tile_constants(self.dims[3], blocking, self.split_walk);
        let shared = [
            params,
            &q.handle,
            &k.handle,
            &v.handle,
            &self.mask.group_of,
            &self.mask.allowed,
            &self.mask.tile_class,
        ];
        let buffers: Vec<&Handle> = shared.into_iter().chain(own.iter().copied()).collect();
        launch_with_rows(client, kernel, constants, self.io, grid, &buffers);
    }
}

/// A tile kernel's compile-time constants at head width `dim` (common.wgsl, tiles.wgsl).
pub(super) fn tile_constants(dim: usize, blocking: Blocking, split_walk: bool) -> Constants {
    let lanes = dim.div_ceil(4) as u32;
    vec![
        ("dim", dim as u32),
        ("lanes", lanes),
        ("rows", blocking.rows),
        ("invocations", blocking.invocations),
        ("parts", blocking.parts),
        ("log2_parts", blocking.parts.trailing_zeros()),
        ("buffers", blocking.buffers),
        (
            "tile_vec4s",
            blocking.buffers * TILE as u32 * blocking.tile_lanes(lanes),
        ),
        // Only the backward reads these; the forward's source has no such placeholders.
        ("dq_row_groups", blocking.dq_row_groups(lanes)),
        ("dq_columns", blocking.dq_columns(lanes)),
        ("exchange_len", blocking.exchange_len()),
        ("split_walk", u32::from(split_walk)),
        ("broadcast", u32::from(blocking.broadcast)),
    ]
}

/// The io element type of the op's tensors: q's dtype (`fused_op.rs` has checked that k, v, out and dout
/// share it and that it is f32 or f16).
fn io_element(q: &CubeTensor) -> IoElement {
    IoElement::of(q.dtype)
        .expect("the fused attention takes f32 or f16 tensors (checked by its entry points)")
}

impl FusedAttentionBackend for CubeBackend {
    fn fused_masked_attention_forward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let io = io_element(&q);
        let (q, k, v) = (bindable_as(q, io), bindable_as(k, io), bindable_as(v, io));
        let client = q.client.clone();
        let setup = setup(&client, &q, &layout, io);
        let [b, h, s, _] = setup.dims;
        let out = empty_as(&q, &setup.dims, io);
        let lse = empty_f32(&q, &[b, h, s]);
        // Each own row's acc (lanes vec4s) and (m, l) between dispatches (forward.wgsl).
        let own_rows = setup.forward_grid[0] as usize * setup.forward.own();
        let carry = setup.carry(&q, &[b * h, own_rows, setup.lanes as usize + 1, 4]);
        // The dispatches run in submission order, each continuing the walk of the one before.
        for pass_params in &setup.forward_passes {
            setup.launch_tiles(
                &client,
                pass_params,
                TileKernel::Forward,
                setup.forward_grid,
                [&q, &k, &v],
                &[&out.handle, &lse.handle, &carry.handle],
                setup.forward,
            );
        }
        (out, lse)
    }

    fn fused_masked_attention_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        out: FloatTensor<Self>,
        lse: FloatTensor<Self>,
        dout: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let io = io_element(&q);
        let (q, k, v) = (bindable_as(q, io), bindable_as(k, io), bindable_as(v, io));
        let (out, lse, dout) = (bindable_as(out, io), bindable(lse), bindable_as(dout, io));
        let client = q.client.clone();
        let setup = setup(&client, &q, &layout, io);
        let [b, h, s, _] = setup.dims;
        let delta = empty_f32(&q, &[b, h, s]);
        launch_with_rows(
            &client,
            ROW_DELTA,
            setup.constants.clone(),
            setup.io,
            setup.delta_grid,
            &[&setup.params, &dout.handle, &out.handle, &delta.handle],
        );
        let (dk, dv) = (empty_as(&q, &setup.dims, io), empty_as(&q, &setup.dims, io));
        let chunks = setup.chunk_grid[0] as usize;
        let dq_stride = setup.backward.dq_stride(setup.lanes);
        let padded_rows = s.div_ceil(TILE) * TILE;
        let dq_partial = empty_f32(&q, &[chunks, b, h, padded_rows, 4 * dq_stride as usize]);
        // Each own key's dk and dv sums between dispatches (backward_one_pass.wgsl).
        let own_keys = s.div_ceil(setup.backward.own()) * setup.backward.own();
        let carry = setup.carry(&q, &[b * h, own_keys, 2 * setup.lanes as usize, 4]);
        // The dispatches run in submission order, so each chunk's dq partial gets its spans in order and
        // each span's walk continues where the dispatch before left it.
        for pass_params in &setup.backward_passes {
            setup.launch_tiles(
                &client,
                pass_params,
                TileKernel::Backward,
                setup.chunk_grid,
                [&q, &k, &v],
                &[
                    &dout.handle,
                    &lse.handle,
                    &delta.handle,
                    &dk.handle,
                    &dv.handle,
                    &dq_partial.handle,
                    &carry.handle,
                ],
                setup.backward,
            );
        }
        let dq = empty_as(&q, &setup.dims, io);
        let mut sum_constants = setup.constants.clone();
        sum_constants.push(("dq_stride", dq_stride));
        launch_with_rows(
            &client,
            BACKWARD_DQ_SUM,
            sum_constants,
            setup.io,
            setup.delta_grid,
            &[&setup.params, &dq_partial.handle, &dq.handle],
        );
        (dq, dk, dv)
    }
}
