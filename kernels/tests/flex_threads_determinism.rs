//! Burn's CPU backend (Flex, built with its rayon and SIMD features) gives the same bytes at any thread
//! count for the ops the label models are made of, at sizes above its parallel thresholds: matmuls (one
//! matrix, batched, broadcast), convolutions, reductions along an axis and over everything, softmax,
//! elementwise maths and gathers, Flex's layer norm, our preprocessing resample op and our host ops (the
//! vectorised softmax and GELU, the tap tables, the dense products with what follows them, the depthwise
//! convolutions and the attention on a fused projection). Each op runs in rayon pools of 1, 2 and 3
//! threads.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use burn::tensor::activation::{gelu, softmax};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Int, Tensor, TensorData};

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

fn bits<const D: usize>(t: Tensor<D>) -> Vec<u32> {
    t.try_into_vec_as::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

/// Runs `op` on fixed inputs at 1, 2 and 3 threads and requires identical bytes.
fn same_bytes_at_any_thread_count<const D: usize>(
    what: &str,
    op: impl Fn(&Device) -> Tensor<D> + Sync,
) {
    let device = Device::flex();
    let one = in_pool(1, || bits(op(&device)));
    assert!(one.iter().any(|&b| b != 0), "{what}: all zeros");
    for threads in [2, 3] {
        let other = in_pool(threads, || bits(op(&device)));
        let differing = one.iter().zip(&other).filter(|(a, b)| a != b).count();
        assert_eq!(
            differing, 0,
            "{what}: {differing} values differ at {threads} threads"
        );
    }
}

/// Deterministic input in [-1, 1) from a counter-based hash of `seed` and the index.
fn input<const D: usize>(shape: [usize; D], seed: u64, device: &Device) -> Tensor<D> {
    let count: usize = shape.iter().product();
    let values: Vec<f32> = (0..count as u64)
        .map(|i| {
            let mut h = (i ^ (seed << 40)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            h ^= h >> 31;
            h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
            h ^= h >> 29;
            (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

#[test]
fn flex_matmuls_are_thread_count_independent() {
    same_bytes_at_any_thread_count("matmul 1568×2401 · 2401×384", |d| {
        input([1568, 2401], 1, d).matmul(input([2401, 384], 2, d))
    });
    same_bytes_at_any_thread_count("batched matmul", |d| {
        input([16, 197, 64], 3, d).matmul(input([16, 64, 197], 4, d))
    });
    same_bytes_at_any_thread_count("broadcast matmul", |d| {
        input([2, 784, 384], 5, d).matmul(input([1, 384, 1536], 6, d))
    });
}

#[test]
fn flex_convolutions_are_thread_count_independent() {
    same_bytes_at_any_thread_count("conv2d 3×3", |d| {
        conv2d(
            input([2, 64, 48, 64], 7, d),
            input([96, 64, 3, 3], 8, d),
            Some(input([96], 9, d)),
            ConvOptions::new([1, 1], [1, 1], [1, 1], 1),
        )
    });
    same_bytes_at_any_thread_count("patch-embedding conv2d 14×14 stride 14", |d| {
        conv2d(
            input([1, 3, 518, 518], 10, d),
            input([384, 3, 14, 14], 11, d),
            None,
            ConvOptions::new([14, 14], [0, 0], [1, 1], 1),
        )
    });
}

#[test]
fn flex_reductions_softmax_and_elementwise_are_thread_count_independent() {
    same_bytes_at_any_thread_count("sum over everything", |d| input([1024, 1024], 13, d).sum());
    same_bytes_at_any_thread_count("mean over everything", |d| {
        input([3, 1000, 700], 14, d).mean()
    });
    same_bytes_at_any_thread_count("sum and mean along an axis", |d| {
        let x = input([1370, 1536], 15, d);
        x.clone().sum_dim(1) + x.mean_dim(1)
    });
    same_bytes_at_any_thread_count("sum along the first axis", |d| {
        input([4096, 384], 16, d).sum_dim(0)
    });
    same_bytes_at_any_thread_count("softmax", |d| softmax(input([6, 1370, 1370], 17, d), 2));
    same_bytes_at_any_thread_count("gelu, exp, tanh, sqrt", |d| {
        let x = input([1370, 1536], 18, d);
        gelu(x.clone()) + x.clone().exp() + x.clone().tanh() + x.abs().sqrt()
    });
    same_bytes_at_any_thread_count("argmax and gather", |d| {
        let x = input([2048, 512], 19, d);
        let index: Tensor<2, Int> = x.clone().argmax(1);
        x.gather(1, index)
    });
}

/// The preprocessing ops as Burn ops (their Flex paths run frames in parallel).
#[test]
fn flex_preprocessing_resample_is_thread_count_independent() {
    let pixels = deltavla_kernels::testing::synthetic_frames(5, 61, 83, 7);
    let batch = deltavla_kernels::FrameBatch::new("test", 5, 61, 83, &pixels).unwrap();
    same_bytes_at_any_thread_count("Depth-Anything preprocessing", |d| {
        deltavla_kernels::preprocess::DepthAnythingPreprocess::with_input_size(70)
            .to_tensor(&batch, d)
            .unwrap()
    });
    same_bytes_at_any_thread_count("SAM preprocessing", |d| {
        deltavla_kernels::preprocess::SamPreprocess::with_target_length(96)
            .to_tensor(&batch, d)
            .unwrap()
    });
}

#[test]
fn our_host_ops_and_flex_layer_norm_are_thread_count_independent() {
    use burn::tensor::module::layer_norm;
    use deltavla_core::taps::align_corners_linear;
    use deltavla_kernels::activation;
    use deltavla_kernels::axis_taps::apply_axis_taps;

    same_bytes_at_any_thread_count("our softmax over the last axis", |d| {
        activation::softmax_last(input([6, 1370, 1370], 21, d))
    });
    same_bytes_at_any_thread_count("our exact GELU", |d| {
        activation::gelu(input([1370, 1536], 22, d))
    });
    same_bytes_at_any_thread_count("Flex's layer norm", |d| {
        layer_norm(
            input([1370, 384], 23, d),
            input([384], 24, d),
            Some(input([384], 25, d)),
            1e-6,
        )
    });
    same_bytes_at_any_thread_count("tap tables along the width and the height", |d| {
        let x = input([1, 64, 74, 74], 26, d);
        let x = apply_axis_taps(x, 3, &align_corners_linear(74, 148));
        apply_axis_taps(x, 2, &align_corners_linear(74, 148))
    });
}

#[test]
fn the_dense_ops_and_the_qkv_attention_are_thread_count_independent() {
    use deltavla_kernels::dense::{self, Then};
    use deltavla_kernels::qkv_attention::{qkv_attention, QkvLayout};

    same_bytes_at_any_thread_count("linear with LayerScale, residual and GELU", |d| {
        let then = Then::plus_scaled(input([1370, 384], 31, d), input([384], 32, d)).then_gelu();
        dense::linear(
            input([1370, 1536], 33, d),
            input([1536, 384], 34, d),
            Some(input([384], 35, d)),
            then,
        )
    });
    same_bytes_at_any_thread_count("depthwise convolution, stride 2, with GELU", |d| {
        let geometry = (2, 1, 96);
        dense::conv2d(
            input([1, 96, 129, 131], 36, d),
            input([96, 1, 3, 3], 37, d),
            Some(input([96], 38, d)),
            geometry,
            Then::gelu(),
        )
    });
    same_bytes_at_any_thread_count("channels-last depthwise convolution", |d| {
        dense::depthwise_conv2d_channels_last(
            input([1, 64, 64, 160], 39, d),
            input([160, 1, 3, 3], 40, d),
            Some(input([160], 41, d)),
            (1, 1),
            Then::nothing(),
        )
    });
    same_bytes_at_any_thread_count("attention on a fused projection (DINOv2's layout)", |d| {
        qkv_attention(
            input([1, 1370, 1152], 42, d),
            6,
            QkvLayout::PartsThenHeads,
            None,
        )
    });
    same_bytes_at_any_thread_count(
        "window attention with offset biases (TinyViT's layout)",
        |d| {
            let bias = input([5, 196, 196], 43, d);
            qkv_attention(
                input([21, 196, 480], 44, d),
                5,
                QkvLayout::HeadsThenParts,
                Some(bias),
            )
        },
    );
}
