//! Parity of the fused masked attention (forward, log-sum-exp, dq, dk, dv) with the float64 PyTorch reference
//! in the golden fixtures, for the PWKE and the CV-Atten masks: the Burn op on wgpu (our WGSL kernels;
//! lavapipe in CI) and on Flex (the plain-Burn path), both as forward/backward building blocks and through
//! Autodiff (the hand-written backward); and the f64 CPU reference. Everything (shapes, masks, tolerances) is
//! read from manifest.json.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use burn::backend::DispatchDevice;
use burn::tensor::{Device, Tensor, TensorData};
use deltavla_kernels::attention::{
    fused_masked_attention, fused_masked_attention_backward, fused_masked_attention_forward,
    AttentionLayout, AttentionShape, GroupMask, MaskedAttention, TileBlocking,
};
use deltavla_kernels::burn_device_tests;
use deltavla_kernels::testing::fixtures::{as_usize, Consumer, Fixture, Manifest, TensorFile};
use deltavla_kernels::testing::{assert_close, host_values};
use deltavla_kernels::KernelError;

/// What a case reads: the inputs, its mask in all three forms, and the expected outputs (the Autodiff path
/// produces no log-sum-exp, so it reads none).
const PWKE: Consumer = Consumer {
    fixture: "masked_attention",
    files: &["io"],
    tensors: &["q", "k", "v", "dout", "pwke_*"],
};
const PWKE_WITHOUT_LSE: Consumer = Consumer {
    fixture: "masked_attention",
    files: &["io"],
    tensors: &[
        "q",
        "k",
        "v",
        "dout",
        "pwke_group_ids",
        "pwke_allowed",
        "pwke_mask",
        "pwke_out",
        "pwke_d*",
    ],
};
const CV: Consumer = Consumer {
    fixture: "masked_attention",
    files: &["io"],
    tensors: &["q", "k", "v", "dout", "cv_*"],
};
const CV_WITHOUT_LSE: Consumer = Consumer {
    fixture: "masked_attention",
    files: &["io"],
    tensors: &[
        "q",
        "k",
        "v",
        "dout",
        "cv_group_ids",
        "cv_allowed",
        "cv_mask",
        "cv_out",
        "cv_d*",
    ],
};

/// The f16 test reads the inputs and the mask only (its reference is the f64 one on rounded inputs).
const PWKE_INPUTS: Consumer = Consumer {
    fixture: "masked_attention",
    files: &["io"],
    tensors: &[
        "q",
        "k",
        "v",
        "dout",
        "pwke_group_ids",
        "pwke_allowed",
        "pwke_mask",
    ],
};
const CV_INPUTS: Consumer = Consumer {
    fixture: "masked_attention",
    files: &["io"],
    tensors: &[
        "q",
        "k",
        "v",
        "dout",
        "cv_group_ids",
        "cv_allowed",
        "cv_mask",
    ],
};

fn consumer(mask_name: &str, with_lse: bool) -> &'static Consumer {
    match (mask_name, with_lse) {
        ("pwke", true) => &PWKE,
        ("pwke", false) => &PWKE_WITHOUT_LSE,
        ("cv", true) => &CV,
        ("cv", false) => &CV_WITHOUT_LSE,
        _ => panic!("no mask '{mask_name}' in this test"),
    }
}

struct Case {
    fixture: Fixture,
    io: TensorFile,
    mask_name: &'static str,
    mask: GroupMask,
    dims: [usize; 4],
}

impl Case {
    fn load(mask_name: &'static str, with_lse: bool) -> Case {
        Case::load_with(consumer(mask_name, with_lse), mask_name)
    }

    fn load_with(consumer: &Consumer, mask_name: &'static str) -> Case {
        let fixture = Manifest::load().fixture(consumer);
        let config = fixture.config();
        let layout = &config["masks"][mask_name];
        let sizes: Vec<usize> = layout["group_sizes"]
            .as_array()
            .expect("group_sizes")
            .iter()
            .map(|v| as_usize(v, "group_sizes"))
            .collect();
        let allowed: Vec<bool> = layout["allowed"]
            .as_array()
            .expect("allowed")
            .iter()
            .flat_map(|row| {
                row.as_array()
                    .expect("allowed row")
                    .iter()
                    .map(|v| v.as_u64() == Some(1))
                    .collect::<Vec<_>>()
            })
            .collect();
        let allowed_table = allowed.clone();
        let mask = GroupMask::from_sizes(&sizes, allowed).expect("fixture mask");
        let dims = [
            fixture.config_usize("B"),
            fixture.config_usize("H"),
            fixture.config_usize("S"),
            fixture.config_usize("D"),
        ];
        // The group layout must reproduce the fixture's dense mask, its per-token group ids and its
        // group-pair table exactly.
        let s = dims[2];
        let io = fixture.tensors("io");
        let dense = io.bool(&format!("{mask_name}_mask"));
        for i in 0..s {
            for j in 0..s {
                assert_eq!(mask.allows(i, j), dense.data[i * s + j], "mask[{i}][{j}]");
            }
        }
        let group_ids = io.i64(&format!("{mask_name}_group_ids")).data;
        let mut expected_ids = Vec::new();
        for (group, size) in sizes.iter().enumerate() {
            expected_ids.extend(std::iter::repeat_n(group as i64, *size));
        }
        assert_eq!(
            group_ids, expected_ids,
            "{mask_name}_group_ids vs config.group_sizes"
        );
        let table = io.bool(&format!("{mask_name}_allowed"));
        assert_eq!(
            table.shape,
            vec![sizes.len(), sizes.len()],
            "{mask_name}_allowed shape"
        );
        assert_eq!(
            table.data, allowed_table,
            "{mask_name}_allowed vs config.allowed"
        );
        Case {
            fixture,
            io,
            mask_name,
            mask,
            dims,
        }
    }

    fn input(&self, name: &str) -> Vec<f32> {
        self.io.f32(name).data
    }

    fn check(&self, what: &str, on: &str, actual: &[f32]) {
        let name = format!("{}_{what}", self.mask_name);
        assert_close(
            &format!("{name} on {on}"),
            actual,
            &self.io.f32(&name).data,
            self.fixture.tolerance(&name),
        );
    }

    fn tensor(&self, name: &str, device: &Device) -> Tensor<4> {
        Tensor::from_data(TensorData::new(self.input(name), self.dims), device)
    }

    fn layout(&self) -> AttentionLayout {
        AttentionLayout::new(self.mask.clone(), self.dims[3]).expect("layout")
    }
}

/// The building blocks: forward (out, lse) and backward (dq, dk, dv) from the saved lse.
fn blocks(device: Device, mask_name: &'static str) {
    blocks_with(device, mask_name, TileBlocking::Auto);
}

fn blocks_with(device: Device, mask_name: &'static str, blocking: TileBlocking) {
    let case = Case::load(mask_name, true);
    let layout = case.layout().with_blocking(blocking);
    let on = format!("{device:?}");
    let (q, k, v, dout) = (
        case.tensor("q", &device),
        case.tensor("k", &device),
        case.tensor("v", &device),
        case.tensor("dout", &device),
    );
    let (out, lse) =
        fused_masked_attention_forward(q.clone(), k.clone(), v.clone(), &layout).unwrap();
    case.check("out", &on, &host_values(out.clone()));
    case.check("lse", &on, &host_values(lse.clone()));
    let (dq, dk, dv) = fused_masked_attention_backward(q, k, v, out, lse, dout, &layout).unwrap();
    case.check("dq", &on, &host_values(dq));
    case.check("dk", &on, &host_values(dk));
    case.check("dv", &on, &host_values(dv));
}

/// Through Autodiff: `sum(out · dout)`'s gradients come from the hand-written backward.
fn autodiff(device: Device, mask_name: &'static str) {
    autodiff_with(device, mask_name, TileBlocking::Auto);
}

fn autodiff_with(device: Device, mask_name: &'static str, blocking: TileBlocking) {
    let case = Case::load(mask_name, false);
    let layout = case.layout().with_blocking(blocking);
    let device = device.autodiff();
    let on = format!("{device:?} (autodiff)");
    let (q, k, v) = (
        case.tensor("q", &device).require_grad(),
        case.tensor("k", &device).require_grad(),
        case.tensor("v", &device).require_grad(),
    );
    let dout = case.tensor("dout", &device);
    let out = fused_masked_attention(q.clone(), k.clone(), v.clone(), &layout).unwrap();
    case.check("out", &on, &host_values(out.clone()));
    let grads = (out * dout).sum().backward();
    let grad = |t: &Tensor<4>| host_values(t.grad(&grads).expect("a gradient"));
    case.check("dq", &on, &grad(&q));
    case.check("dk", &on, &grad(&k));
    case.check("dv", &on, &grad(&v));
}

fn reference(mask_name: &'static str) {
    let case = Case::load(mask_name, true);
    let [b, h, s, d] = case.dims;
    let attention = MaskedAttention::new(case.mask.clone(), d);
    let shape = AttentionShape {
        batch_heads: b * h,
        seq: s,
        dim: d,
    };
    let (q, k, v, dout) = (
        case.input("q"),
        case.input("k"),
        case.input("v"),
        case.input("dout"),
    );
    let (out, lse) = attention.forward(shape, &q, &k, &v).unwrap();
    case.check("out", "cpu reference", &out);
    case.check("lse", "cpu reference", &lse);
    let grads = attention
        .backward(shape, &q, &k, &v, &out, &lse, &dout)
        .unwrap();
    case.check("dq", "cpu reference", &grads.dq);
    case.check("dk", "cpu reference", &grads.dk);
    case.check("dv", "cpu reference", &grads.dv);
}

/// The split-heads blocking (the one for GPUs: groups of invocations share each row's head dimension and add
/// their partial dot products with subgroup shuffles or through workgroup memory) against the fixtures, on
/// lavapipe, which has 8-wide subgroups; Flex ignores the blocking.
fn split_heads(device: Device) {
    for subgroups in [false, true] {
        let blocking = TileBlocking::SplitHeads { subgroups };
        for mask_name in ["pwke", "cv"] {
            blocks_with(device.clone(), mask_name, blocking);
            autodiff_with(device.clone(), mask_name, blocking);
        }
    }
}

burn_device_tests! {
    fn masked_attention_parity_split_heads(device) { split_heads(device) }
    fn masked_attention_parity_pwke(device) { blocks(device, "pwke") }
    fn masked_attention_parity_cv(device) { blocks(device, "cv") }
    fn masked_attention_parity_autodiff_pwke(device) { autodiff(device, "pwke") }
    fn masked_attention_parity_autodiff_cv(device) { autodiff(device, "cv") }
}

#[test]
fn masked_attention_parity_cpu_reference() {
    reference("pwke");
    reference("cv");
}

#[test]
fn tiles_of_forbidden_group_pairs_are_classified_for_skipping() {
    // obs 32, region 32, world 32: region may not see world → the two 16×16 tiles per region-row/world-col
    // block pair are skipped: 4 of 36 tiles.
    let allowed = vec![true, true, true, true, true, false, true, true, true];
    let mask = GroupMask::from_sizes(&[32, 32, 32], allowed).unwrap();
    let classes = mask.tile_classes();
    assert_eq!(classes.len(), 36);
    assert_eq!(classes.iter().filter(|&&c| c == 0).count(), 4);
    assert!((mask.skipped_tile_fraction() - 4.0 / 36.0).abs() < 1e-12);
}

#[test]
fn rows_with_no_allowed_key_are_an_error_not_nan() {
    let err = GroupMask::from_sizes(&[4, 4], vec![true, false, false, false]).unwrap_err();
    assert!(
        matches!(err, KernelError::InvalidInput { .. })
            && err.to_string().contains("no allowed key"),
        "{err}"
    );
    let mask = GroupMask::from_sizes(&[4], vec![true]).unwrap();
    let layout = AttentionLayout::new(mask, 200).unwrap();
    let device = Device::flex();
    let x = || Tensor::<4>::zeros([1, 1, 4, 200], &device);
    let err = fused_masked_attention(x(), x(), x(), &layout).unwrap_err();
    assert!(err.to_string().contains("exceeds 128"), "{err}");
    let short = Tensor::<4>::zeros([1, 1, 3, 8], &device);
    let err = fused_masked_attention(short.clone(), short.clone(), short, &layout).unwrap_err();
    assert!(err.to_string().contains("covers 4 tokens"), "{err}");
}

/// Any S (not a multiple of the 16-token tile) and D up to 128 (also not a multiple of the kernels' 4-wide
/// lanes): the wgpu kernels and the plain-Burn path agree with the f64 reference on a ragged layout with
/// skipped, full and mixed tiles. The longer layout has more key tiles than the one-pass backward has
/// chunks, so each chunk sums several tiles into its dq partial.
fn ragged(device: Device) {
    for d in [128, 13] {
        ragged_case(&device, &[13, 11, 13], d);
    }
    ragged_case(&device, &[101, 93, 109], 13);
    // lavapipe's wide heads without subgroups (4 whole rows, at D = 68, the narrowest wide head: lavapipe
    // compiles it faster than D = 128); with them, half rows in pairs, which is what the device's own
    // choice is on lavapipe (the same bits).
    let blocking = |blocking| move |layout: AttentionLayout| layout.with_blocking(blocking);
    ragged_outputs(
        &device,
        &[13, 11, 13],
        68,
        blocking(TileBlocking::ManyRows { subgroups: false }),
    );
    let own_choice = ragged_outputs(&device, &[13, 11, 13], 128, |layout| layout);
    let pairs = ragged_outputs(
        &device,
        &[13, 11, 13],
        128,
        blocking(TileBlocking::ManyRows { subgroups: true }),
    );
    assert_same_bits(&pairs, &own_choice, "D = 128, the device's own blocking");
}

fn ragged_case(device: &Device, sizes: &[usize], d: usize) {
    ragged_outputs(device, sizes, d, |layout| layout);
}

/// `ragged_case` with the layout as `adjust` makes it (its wgpu options); returns out, lse, dq, dk and dv,
/// all checked against the f64 reference.
fn ragged_outputs(
    device: &Device,
    sizes: &[usize],
    d: usize,
    adjust: impl Fn(AttentionLayout) -> AttentionLayout,
) -> Vec<Vec<f32>> {
    let (b, h, s) = (1, 2, sizes.iter().sum::<usize>());
    let allowed = vec![true, false, true, true, true, false, false, true, true];
    let mask = GroupMask::from_sizes(sizes, allowed).unwrap();
    let layout = adjust(AttentionLayout::new(mask.clone(), d).unwrap());
    let n = b * h * s * d;
    let values = |seed: u32| -> Vec<f32> {
        (0..n as u32)
            .map(|i| {
                let x = (i.wrapping_mul(2_654_435_761).wrapping_add(seed * 97)) % 1000;
                x as f32 / 500.0 - 1.0
            })
            .collect()
    };
    let (q, k, v, dout) = (values(1), values(2), values(3), values(4));
    let reference = MaskedAttention::new(mask, d);
    let shape = AttentionShape {
        batch_heads: b * h,
        seq: s,
        dim: d,
    };
    let (out_ref, lse_ref) = reference.forward(shape, &q, &k, &v).unwrap();
    let grads_ref = reference
        .backward(shape, &q, &k, &v, &out_ref, &lse_ref, &dout)
        .unwrap();
    let t = |x: &[f32]| Tensor::<4>::from_data(TensorData::new(x.to_vec(), [b, h, s, d]), device);
    let (out, lse) = fused_masked_attention_forward(t(&q), t(&k), t(&v), &layout).unwrap();
    // f32 kernels against the f64 reference over 128-long dot products.
    let tolerance = deltavla_kernels::testing::Tolerance {
        max_abs: 1e-4,
        max_rel: 1e-4,
    };
    assert_close(
        &format!("ragged out S={s} D={d}"),
        &host_values(out.clone()),
        &out_ref,
        tolerance,
    );
    assert_close(
        &format!("ragged lse S={s} D={d}"),
        &host_values(lse.clone()),
        &lse_ref,
        tolerance,
    );
    let (dq, dk, dv) = fused_masked_attention_backward(
        t(&q),
        t(&k),
        t(&v),
        out.clone(),
        lse.clone(),
        t(&dout),
        &layout,
    )
    .unwrap();
    let outputs = vec![
        host_values(out),
        host_values(lse),
        host_values(dq),
        host_values(dk),
        host_values(dv),
    ];
    for (name, got, expected) in [
        ("dq", &outputs[2], &grads_ref.dq),
        ("dk", &outputs[3], &grads_ref.dk),
        ("dv", &outputs[4], &grads_ref.dv),
    ] {
        assert_close(
            &format!("ragged {name} S={s} D={d}"),
            got,
            expected,
            tolerance,
        );
    }
    outputs
}

burn_device_tests! {
    fn any_sequence_length_and_head_dim_128(device) { ragged(device) }
}

/// The split-heads blocking at widths its groups split differently: D = 20 (5 vec4s in 2 parts, so one
/// padding lane), 68 (17 in 8: 7 padding lanes) and 128 (32 in 8), each within the reference's tolerance
/// (`ragged_outputs`), with the same bits whether the groups add their partials with subgroup shuffles or
/// through workgroup memory, and with the same bits when the walks are split (carrying a split row's state);
/// S = 37 in three groups, and 303 at D = 20 (more key spans than the backward has chunks).
fn split_heads_ragged(device: Device) {
    let blocking = |subgroups| {
        move |layout: AttentionLayout| layout.with_blocking(TileBlocking::SplitHeads { subgroups })
    };
    for (sizes, d) in [
        (&[13, 11, 13][..], 20),
        (&[13, 11, 13], 68),
        (&[13, 11, 13], 128),
        (&[101, 93, 109], 20),
    ] {
        let shared = ragged_outputs(&device, sizes, d, blocking(false));
        let shuffled = ragged_outputs(&device, sizes, d, blocking(true));
        assert_same_bits(
            &shared,
            &shuffled,
            &format!("D = {d}, with and without subgroups"),
        );
    }
    let split_walk = ragged_outputs(&device, &[101, 93, 109], 20, |layout| {
        blocking(true)(layout).with_tiles_per_dispatch(3).unwrap()
    });
    let whole = ragged_outputs(&device, &[101, 93, 109], 20, blocking(true));
    assert_same_bits(
        &whole,
        &split_walk,
        "D = 20, split heads, 3 tiles per dispatch",
    );
}

burn_device_tests! {
    fn split_heads_agree_with_and_without_subgroups(device) { split_heads_ragged(device) }
}

/// The many-rows blocking with subgroups reads each staged row once per subgroup and broadcasts it to the
/// subgroup's lanes where the adapter's subgroups are 8 wide (lavapipe's; tiles.wgsl's BROADCAST), and
/// without subgroups every invocation reads its own: within the reference's tolerance (`ragged_outputs`)
/// and the same bits either way. D = 13: 4 vec4s a row, the last one padded, so half the lanes load past
/// the row; S = 303, several key spans per backward chunk, so the dq sums read several buffers of ds. The
/// broadcast kernels at D = 13 are those `any_sequence_length_and_head_dim_128` runs (lavapipe's own
/// choice), so only the others compile anew; wider heads, whose lanes load two vec4s or more, broadcast in
/// the other wgpu tests on lavapipe.
fn many_rows_broadcast(device: Device) {
    let blocking = |subgroups| {
        move |layout: AttentionLayout| layout.with_blocking(TileBlocking::ManyRows { subgroups })
    };
    let sizes = [101, 93, 109];
    let own_reads = ragged_outputs(&device, &sizes, 13, blocking(false));
    let broadcast = ragged_outputs(&device, &sizes, 13, blocking(true));
    assert_same_bits(
        &own_reads,
        &broadcast,
        "D = 13, many rows with and without subgroups",
    );
}

burn_device_tests! {
    fn many_rows_agree_with_and_without_broadcasts(device) { many_rows_broadcast(device) }
}

/// A long sequence gets all of its gradients: lavapipe ends every loop of a shader invocation once they have
/// run 65,535 iterations between them, which a backward workgroup walking all of its chunk's key spans in one
/// dispatch passed at S = 4096 (dk and dv of the later spans stayed zero, and no error was raised).
fn long_sequence(device: Device) {
    ragged_case(&device, &[1500, 1300, 1296], 13);
}

burn_device_tests! {
    fn long_sequences_get_every_gradient(device) { long_sequence(device) }
}

/// A walk over the other side's tiles split across dispatches (the forward's over key tiles, the
/// backward's over query tiles, for lavapipe's loop limit) carries each row's state between them exactly:
/// the same bits as one dispatch per walk, and within the reference's tolerance. S = 700 has 44 tiles, and at
/// D = 13 11 key spans in 8 chunks, so the backward's second span pass is split too; D = 68 blocks its
/// rows as the wide heads do (up to 128), for less compiling than D = 128 (lavapipe compiles the split
/// kernels anew: this test is about a minute of a cold run). A bound of 1 tile makes a dispatch of every tile.
fn split_walks(device: Device) {
    for d in [13, 68] {
        let sizes = [300, 250, 150];
        let tiles_per_dispatch =
            |tiles| move |layout: AttentionLayout| layout.with_tiles_per_dispatch(tiles).unwrap();
        let whole = ragged_outputs(&device, &sizes, d, tiles_per_dispatch(usize::MAX));
        for tiles in [1, 5] {
            let split = ragged_outputs(&device, &sizes, d, tiles_per_dispatch(tiles));
            assert_same_bits(
                &whole,
                &split,
                &format!("D = {d}, {tiles} tiles per dispatch"),
            );
        }
    }
}

fn assert_same_bits(expected: &[Vec<f32>], actual: &[Vec<f32>], case: &str) {
    for (name, (a, b)) in ["out", "lse", "dq", "dk", "dv"]
        .iter()
        .zip(expected.iter().zip(actual))
    {
        let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "{name} differs at {case}");
    }
}

burn_device_tests! {
    fn split_walks_give_the_same_bits(device) { split_walks(device) }
}

/// Where a device's workgroup memory cannot hold the kernels' preferred blocking, they stage one tile at a
/// time (the same arithmetic: the same bits) and then give each invocation fewer rows (a different order
/// of sums: within the reference's tolerance, which `ragged_outputs` checks). At D = 13 the forward's 8
/// rows per invocation need 8,320 bytes with two tiles staged and the backward's 12,416 (the host's count,
/// tested against the kernels' declarations in blocking.rs), so 8 KiB leaves the rows and stages one
/// tile, and 4 KiB also takes the rows down to 2. S = 303 in three groups, so a workgroup's rows meet
/// tiles of every class.
fn short_workgroup_memory(device: Device) {
    let sizes = [101, 93, 109];
    let cap = |bytes| move |layout: AttentionLayout| layout.with_workgroup_memory(bytes);
    let preferred = ragged_outputs(&device, &sizes, 13, |layout| layout);
    let one_tile = ragged_outputs(&device, &sizes, 13, cap(8 << 10));
    assert_same_bits(
        &preferred,
        &one_tile,
        "D = 13 with 8 KiB of workgroup memory",
    );
    ragged_outputs(&device, &sizes, 13, cap(4 << 10));
}

burn_device_tests! {
    fn masked_attention_parity_short_workgroup_memory(device) { short_workgroup_memory(device) }
}

/// A workgroup-memory budget too small for any blocking is refused with the sizes, before anything runs.
#[test]
fn a_workgroup_memory_budget_too_small_is_refused() {
    let device = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
    let mask = GroupMask::from_sizes(&[20, 12], vec![true, true, true, true]).unwrap();
    let layout = AttentionLayout::new(mask, 8)
        .unwrap()
        .with_workgroup_memory(1024);
    let x = || Tensor::<4>::ones([1, 1, 32, 8], &device);
    let refused = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        fused_masked_attention_forward(x(), x(), x(), &layout)
    }));
    let message = refused.expect_err("a 1 KiB budget must be refused");
    let text = message
        .downcast_ref::<String>()
        .map(String::as_str)
        .unwrap_or_default();
    assert!(
        text.contains("Forward kernel at head width 8") && text.contains("1024 are allowed"),
        "{text}"
    );
}

/// A slice of a larger tensor (its rows start 60 bytes in, not a multiple of wgpu's 256-byte binding
/// alignment) gives the same result as a fresh tensor with the same values. (Burn 0.22 hands such a slice
/// to the op as a fresh buffer, so `cube_wgsl::bindable`'s realignment copy stays a guard.)
fn offset_views(device: Device) {
    let (s, d) = (5, 3);
    let values: Vec<f32> = (0..2 * s * d).map(|i| (i as f32 * 0.37).sin()).collect();
    let big = Tensor::<4>::from_data(TensorData::new(values.clone(), [2, 1, s, d]), &device);
    let view = big.slice([1..2, 0..1, 0..s, 0..d]);
    let fresh = Tensor::<4>::from_data(
        TensorData::new(values[s * d..].to_vec(), [1, 1, s, d]),
        &device,
    );
    let layout = AttentionLayout::new(
        GroupMask::from_sizes(&[2, 3], vec![true, false, true, true]).unwrap(),
        d,
    )
    .unwrap();
    let (from_view, _) =
        fused_masked_attention_forward(view.clone(), view.clone(), view, &layout).unwrap();
    let (from_fresh, _) =
        fused_masked_attention_forward(fresh.clone(), fresh.clone(), fresh, &layout).unwrap();
    assert_eq!(host_values(from_view), host_values(from_fresh));
}

burn_device_tests! {
    fn views_into_a_larger_buffer_work(device) { offset_views(device) }
}

/// On wgpu the layout's mask buffers and the parameters of each input shape are uploaded once per device and
/// kept with the layout (clones share them): repeated calls, from another thread too, reuse them and give the
/// same bytes; a new shape adds its parameters only. Flex uploads nothing.
fn uploads_once(device: Device) {
    let (s, d) = (37, 8);
    let mask = GroupMask::from_sizes(&[20, 17], vec![true, false, true, true]).unwrap();
    let layout = AttentionLayout::new(mask, d).unwrap();
    let values = |b: usize, seed: usize| -> Tensor<4> {
        let data: Vec<f32> = (0..b * s * d)
            .map(|i| ((i * 7 + seed * 13) % 23) as f32 / 11.0 - 1.0)
            .collect();
        Tensor::from_data(TensorData::new(data, [b, 1, s, d]), &device)
    };
    let pass = |layout: &AttentionLayout, b: usize| -> Vec<f32> {
        let (q, k, v, g) = (values(b, 1), values(b, 2), values(b, 3), values(b, 4));
        let (out, lse) =
            fused_masked_attention_forward(q.clone(), k.clone(), v.clone(), layout).unwrap();
        let (dq, dk, dv) =
            fused_masked_attention_backward(q, k, v, out.clone(), lse, g, layout).unwrap();
        [out, dq, dk, dv]
            .into_iter()
            .flat_map(host_values)
            .collect()
    };
    let on_wgpu = matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Cube(_)
    );
    let first = pass(&layout, 1);
    let after_first = layout.device_uploads();
    // The mask buffers, and the shape's parameters: the common set, the forward dispatches' and the
    // backward dispatches'.
    assert_eq!(after_first, if on_wgpu { 4 } else { 0 }, "{device:?}");
    assert_eq!(pass(&layout.clone(), 1), first);
    let from_thread = {
        let layout = layout.clone();
        let pass = &pass;
        std::thread::scope(|scope| scope.spawn(move || pass(&layout, 1)).join().unwrap())
    };
    assert_eq!(from_thread, first);
    assert_eq!(layout.device_uploads(), after_first);
    pass(&layout, 2);
    assert_eq!(layout.device_uploads(), if on_wgpu { 7 } else { 0 });
}

burn_device_tests! {
    fn the_layout_is_uploaded_once_per_device(device) { uploads_once(device) }
}

/// f16 inputs (half-precision storage, f32 arithmetic): q, k, v and dout rounded to f16 go in, out and the
/// gradients come back in f16, lse in f32. The f64 reference is run on the same rounded inputs (and its
/// backward on its own output rounded to f16, which is what the f16 backward reads), so what is measured is
/// the kernels' own error: the f16 rounding of each result (half a step is 2^-11 ≈ 4.9e-4 relative) and the
/// f32 arithmetic. Stated tolerance: |x − ref| ≤ 1e-3·|ref| + 1e-3·max|ref| for out, dq, dk, dv (two
/// half-steps, plus a floor at 1e-3 of the tensor's scale for values near zero, whose error comes from
/// terms of the tensor's full size), 1e-4 + 1e-4·|ref| for the f32 lse. Both the building blocks and the
/// Autodiff path, on the fixture's inputs and masks and on a ragged layout with an odd element count.
fn half_precision(device: Device) {
    use burn::tensor::FloatDType;
    for (mask_name, consumer) in [("pwke", &PWKE_INPUTS), ("cv", &CV_INPUTS)] {
        let case = Case::load_with(consumer, mask_name);
        let inputs = ["q", "k", "v", "dout"].map(|name| case.input(name));
        half_precision_case(&device, mask_name, &case.mask, case.dims, inputs);
    }
    let sizes = [13, 11, 13];
    let allowed = vec![true, false, true, true, true, false, false, true, true];
    let mask = GroupMask::from_sizes(&sizes, allowed).unwrap();
    let dims = [1, 1, 37, 13];
    let n: usize = dims.iter().product();
    let values = |seed: u32| -> Vec<f32> {
        (0..n as u32)
            .map(|i| {
                ((i.wrapping_mul(2_654_435_761).wrapping_add(seed * 97)) % 1000) as f32 / 500.0
                    - 1.0
            })
            .collect()
    };
    half_precision_case(
        &device,
        "ragged",
        &mask,
        dims,
        [values(1), values(2), values(3), values(4)],
    );

    // Mixed element types are an error, not a silent cast.
    let layout = AttentionLayout::new(mask, dims[3]).unwrap();
    let t = Tensor::<4>::from_data(TensorData::new(values(5), dims), &device);
    let err =
        fused_masked_attention(t.clone().cast(FloatDType::F16), t.clone(), t, &layout).unwrap_err();
    assert!(err.to_string().contains("one element type"), "{err}");
}

fn half_precision_case(
    device: &Device,
    label: &str,
    mask: &GroupMask,
    dims: [usize; 4],
    inputs: [Vec<f32>; 4],
) {
    // lavapipe's own blocking, and the GPUs' (split heads, subgroup shuffles).
    for blocking in [
        TileBlocking::Auto,
        TileBlocking::SplitHeads { subgroups: true },
    ] {
        half_precision_blocking(device, label, mask, dims, &inputs, blocking);
    }
}

fn half_precision_blocking(
    device: &Device,
    label: &str,
    mask: &GroupMask,
    dims: [usize; 4],
    inputs: &[Vec<f32>; 4],
    blocking: TileBlocking,
) {
    use burn::tensor::{DType, FloatDType};
    let label = &format!("{label} ({blocking:?})");
    let round =
        |x: &[f32]| -> Vec<f32> { x.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect() };
    let [q, k, v, dout] = inputs.clone().map(|x| round(&x));
    let [b, h, s, d] = dims;
    let shape = AttentionShape {
        batch_heads: b * h,
        seq: s,
        dim: d,
    };
    let reference = MaskedAttention::new(mask.clone(), d);
    let (out_ref, lse_ref) = reference.forward(shape, &q, &k, &v).unwrap();
    let grads_ref = reference
        .backward(shape, &q, &k, &v, &round(&out_ref), &lse_ref, &dout)
        .unwrap();
    let layout = AttentionLayout::new(mask.clone(), d)
        .unwrap()
        .with_blocking(blocking);
    let half_tensor = |x: &[f32], device: &Device| {
        Tensor::<4>::from_data(TensorData::new(x.to_vec(), dims), device).cast(FloatDType::F16)
    };
    let check = |what: &str, actual: Tensor<4>, expected: &[f32]| {
        assert_eq!(actual.dtype(), DType::F16, "{label} {what} on {device:?}");
        let scale = expected.iter().fold(0f32, |m, x| m.max(x.abs())) as f64;
        let actual = host_values(actual);
        let (worst, _) = deltavla_kernels::testing::compare(
            &actual.iter().map(|&x| f64::from(x)).collect::<Vec<_>>(),
            &expected.iter().map(|&x| f64::from(x)).collect::<Vec<_>>(),
            deltavla_kernels::testing::Tolerance {
                max_abs: 0.0,
                max_rel: 0.0,
            },
        );
        println!(
            "f16 {label} {what} on {device:?}: max |error| {worst:.2e} ({:.2e} of max |ref|)",
            worst / scale
        );
        assert_close(
            &format!("f16 {label} {what} on {device:?}"),
            &actual,
            expected,
            deltavla_kernels::testing::Tolerance {
                max_abs: 1e-3 * scale,
                max_rel: 1e-3,
            },
        );
    };

    let (out, lse) = fused_masked_attention_forward(
        half_tensor(&q, device),
        half_tensor(&k, device),
        half_tensor(&v, device),
        &layout,
    )
    .unwrap();
    check("out", out.clone(), &out_ref);
    assert_eq!(lse.dtype(), DType::F32);
    assert_close(
        &format!("f16 {label} lse on {device:?}"),
        &host_values(lse.clone()),
        &lse_ref,
        deltavla_kernels::testing::Tolerance {
            max_abs: 1e-4,
            max_rel: 1e-4,
        },
    );
    let (dq, dk, dv) = fused_masked_attention_backward(
        half_tensor(&q, device),
        half_tensor(&k, device),
        half_tensor(&v, device),
        out,
        lse,
        half_tensor(&dout, device),
        &layout,
    )
    .unwrap();
    check("dq", dq, &grads_ref.dq);
    check("dk", dk, &grads_ref.dk);
    check("dv", dv, &grads_ref.dv);

    let autodiff = device.clone().autodiff();
    let (qa, ka, va) = (
        half_tensor(&q, &autodiff).require_grad(),
        half_tensor(&k, &autodiff).require_grad(),
        half_tensor(&v, &autodiff).require_grad(),
    );
    let out = fused_masked_attention(qa.clone(), ka.clone(), va.clone(), &layout).unwrap();
    check("out (autodiff)", out.clone(), &out_ref);
    let grads = (out * half_tensor(&dout, &autodiff)).sum().backward();
    let grad = |t: &Tensor<4>| t.grad(&grads).expect("a gradient");
    check("dq (autodiff)", grad(&qa), &grads_ref.dq);
    check("dk (autodiff)", grad(&ka), &grads_ref.dk);
    check("dv (autodiff)", grad(&va), &grads_ref.dv);
}

burn_device_tests! {
    fn masked_attention_parity_f16_inputs(device) { half_precision(device) }
}
