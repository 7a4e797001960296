//! The WGSL harness on the real device: dispatches beyond 65,535 workgroups, large reductions (Burn 0.22's
//! full reductions are wrong on lavapipe above ~2^18 elements; ours must not be), and clear errors for bad
//! WGSL and mismatched bindings.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use deltavla_kernels::harness::{Access, CommandBatch, ComputeKernel, DispatchGrid};
use deltavla_kernels::testing::shared_gpu;
use deltavla_kernels::KernelError;

const FILL: &str = r#"
struct Params { items: u32, row_items: u32, _a: u32, _b: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> out: array<u32>;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * params.row_items;
    if (i >= params.items) { return; }
    out[i] = i * 3u + 1u;
}
"#;

// Each workgroup sums 256 consecutive values into one partial; the host repeats until one value is left.
const PARTIAL_SUM: &str = r#"
struct Params { items: u32, row_items: u32, _a: u32, _b: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> values: array<u32>;
@group(0) @binding(2) var<storage, read_write> partials: array<u32>;
var<workgroup> scratch: array<u32, 256>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) lid: u32,
        @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * params.row_items;
    var v = 0u;
    if (i < params.items) { v = values[i]; }
    scratch[lid] = v;
    workgroupBarrier();
    for (var stride = 128u; stride > 0u; stride = stride / 2u) {
        if (lid < stride) { scratch[lid] = scratch[lid] + scratch[lid + stride]; }
        workgroupBarrier();
    }
    if (lid == 0u) { partials[wid.x + wid.y * groups.x] = scratch[0]; }
}
"#;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    items: u32,
    row_items: u32,
    pad: [u32; 2],
}

#[test]
fn dispatch_beyond_65535_workgroups_covers_every_item() {
    let gpu = shared_gpu();
    let items: u32 = (1 << 22) + 3; // 65,537 workgroups of 64: must spill into y
    let kernel = ComputeKernel::new(
        gpu,
        "fill",
        FILL,
        "main",
        &[Access::Uniform, Access::ReadWrite],
    )
    .unwrap();
    let grid = DispatchGrid::for_items(gpu, "fill", u64::from(items), 64).unwrap();
    assert!(grid.y > 1, "{grid:?}");
    let params = gpu.uniform_from(
        "p",
        &Params {
            items,
            row_items: grid.row_items,
            pad: [0; 2],
        },
    );
    let out = gpu.storage_output("out", u64::from(items) * 4);
    kernel.dispatch(gpu, &[&params, &out], grid).unwrap();
    let values: Vec<u32> = gpu.read_back("fill", &out, items as usize).unwrap();
    let wrong = values
        .iter()
        .enumerate()
        .find(|(i, &v)| v != *i as u32 * 3 + 1);
    assert!(wrong.is_none(), "first wrong element: {wrong:?}");
}

#[test]
fn full_sum_of_a_million_ones_is_exact() {
    // The case Burn 0.22.1 gets wrong on lavapipe (it returned 262,132).
    let gpu = shared_gpu();
    let kernel = ComputeKernel::new(
        gpu,
        "partial_sum",
        PARTIAL_SUM,
        "main",
        &[Access::Uniform, Access::ReadOnly, Access::ReadWrite],
    )
    .unwrap();
    let mut items: u32 = 1 << 20;
    let mut values = gpu.storage_from("ones", &vec![1u32; items as usize]);
    while items > 1 {
        let grid = DispatchGrid::for_items(gpu, "partial_sum", u64::from(items), 256).unwrap();
        let groups = grid.x * grid.y;
        let params = gpu.uniform_from(
            "p",
            &Params {
                items,
                row_items: grid.row_items,
                pad: [0; 2],
            },
        );
        let partials = gpu.storage_output("partials", u64::from(groups) * 4);
        let mut batch = CommandBatch::new(gpu, "partial_sum");
        batch
            .record(&kernel, &[&params, &values, &partials], grid)
            .unwrap();
        batch.submit().unwrap();
        values = partials;
        items = groups;
    }
    let total: Vec<u32> = gpu.read_back("partial_sum", &values, 1).unwrap();
    assert_eq!(total[0], 1 << 20);
}

#[test]
fn invalid_wgsl_is_a_compile_error_naming_the_kernel() {
    let gpu = shared_gpu();
    let err = ComputeKernel::new(gpu, "broken", "fn main( {", "main", &[])
        .err()
        .expect("must not compile");
    assert!(matches!(err, KernelError::ShaderCompile { .. }));
    assert!(err.to_string().contains("broken"), "{err}");
}

#[test]
fn wrong_number_of_buffers_is_an_error_not_a_panic() {
    let gpu = shared_gpu();
    let kernel = ComputeKernel::new(
        gpu,
        "fill",
        FILL,
        "main",
        &[Access::Uniform, Access::ReadWrite],
    )
    .unwrap();
    let out = gpu.storage_output("out", 64);
    let grid = DispatchGrid::for_items(gpu, "fill", 16, 64).unwrap();
    let err = kernel.dispatch(gpu, &[&out], grid).unwrap_err();
    assert!(err.to_string().contains("1 buffers bound"), "{err}");
}

/// #20's cooperative-matrix probe: which of f16, subgroups and cooperative matrices each adapter offers and
/// in which shapes (printed, as `prep devices` prints it), with what wgpu promises about them checked.
#[test]
fn cooperative_matrix_probe_reports_every_adapter() {
    let opened = &shared_gpu().adapter;
    let adapters = deltavla_kernels::list_adapters(&Default::default());
    assert!(
        adapters.iter().any(|a| a.name == opened.name),
        "the opened adapter {opened} is not among those listed"
    );
    for adapter in &adapters {
        let offered = &adapter.capabilities;
        eprintln!("{adapter}\n    {offered}");
        if let Some((min, max)) = offered.subgroups {
            assert!(
                min.is_power_of_two() && max.is_power_of_two() && min <= max,
                "{adapter}: subgroup widths {min}..{max}"
            );
        }
        for shape in &offered.cooperative_matrix {
            assert!(shape.m * shape.n * shape.k > 0, "{adapter}: {shape}");
        }
        let line = offered.to_string();
        assert_eq!(
            line.ends_with("cooperative matrix: no"),
            offered.cooperative_matrix.is_empty(),
            "{line}"
        );
    }
}
