//! Test support shared by every crate's tests: the one wgpu device of a test process, a macro that runs a case
//! on every engine, tolerance checks, and the golden-fixture reader.
//!
//! This module is for tests and benchmarks; it panics with a clear message instead of returning errors.

pub mod fixtures;

use std::io::Write;
use std::sync::OnceLock;

use crate::device::{DeviceOptions, DeviceSelector, GpuDevice};

/// The wgpu device all tests of this process share, opened on first use.
///
/// The adapter's name is written straight to stderr, outside libtest's output capture, so every test run
/// shows which device its GPU cases ran on (llvmpipe/lavapipe in CI). A machine without any adapter fails
/// the GPU tests with the device error, which says how to install one.
pub fn shared_gpu() -> &'static GpuDevice {
    static GPU: OnceLock<Result<GpuDevice, String>> = OnceLock::new();
    let opened = GPU.get_or_init(|| {
        let selector = DeviceSelector::from_flag_or_env(None).map_err(|e| e.to_string())?;
        let gpu = GpuDevice::open(&DeviceOptions {
            selector,
            backends: None,
        })
        .map_err(|e| e.to_string())?;
        let line = format!("[deltavla tests] wgpu adapter: {}\n", gpu.describe());
        let _ = std::io::stderr().write_all(line.as_bytes());
        Ok(gpu)
    });
    match opened {
        Ok(gpu) => gpu,
        Err(message) => panic!("GPU tests need a wgpu adapter: {message}"),
    }
}

/// Per-element tolerance `|actual − expected| ≤ max_abs + max_rel · |expected|` (numpy.allclose).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    pub max_abs: f64,
    pub max_rel: f64,
}

impl Tolerance {
    pub const EXACT: Tolerance = Tolerance {
        max_abs: 0.0,
        max_rel: 0.0,
    };
}

/// Summary of a comparison, for messages.
#[derive(Debug, Clone, Copy)]
pub struct Mismatch {
    pub index: usize,
    pub actual: f64,
    pub expected: f64,
}

/// The largest absolute difference and the first element outside the tolerance, if any.
pub fn compare(actual: &[f64], expected: &[f64], tolerance: Tolerance) -> (f64, Option<Mismatch>) {
    let mut max_error = 0f64;
    let mut first_bad = None;
    for (index, (&a, &e)) in actual.iter().zip(expected).enumerate() {
        let error = (a - e).abs();
        if error.is_nan() || error > tolerance.max_abs + tolerance.max_rel * e.abs() {
            first_bad.get_or_insert(Mismatch {
                index,
                actual: a,
                expected: e,
            });
        }
        if !error.is_nan() {
            max_error = max_error.max(error);
        }
    }
    (max_error, first_bad)
}

/// Panics unless `actual` has `expected`'s length and every element is within `tolerance`.
pub fn assert_close<A: Copy + Into<f64>, E: Copy + Into<f64>>(
    what: &str,
    actual: &[A],
    expected: &[E],
    tolerance: Tolerance,
) {
    assert_eq!(
        actual.len(),
        expected.len(),
        "{what}: {} values computed, {} expected",
        actual.len(),
        expected.len()
    );
    let actual: Vec<f64> = actual.iter().map(|&v| v.into()).collect();
    let expected: Vec<f64> = expected.iter().map(|&v| v.into()).collect();
    let (max_error, bad) = compare(&actual, &expected, tolerance);
    if let Some(bad) = bad {
        panic!(
            "{what}: element {} is {} but should be {} (max |error| {max_error:e}, tolerance abs {:e} + rel {:e})",
            bad.index, bad.actual, bad.expected, tolerance.max_abs, tolerance.max_rel
        );
    }
}

/// Defines, for each case, one test per engine: `<case>::cpu_reference` and `<case>::wgpu`. The body sees the
/// engine under the given name and must check its results itself (typically against a fixture).
///
/// ```ignore
/// engine_tests! {
///     fn depth_preprocess_parity_up(engine) { check(engine, "up") }
/// }
/// ```
#[macro_export]
macro_rules! engine_tests {
    ($(fn $case:ident($engine:ident) $body:block)*) => {
        $(
            mod $case {
                #[allow(unused_imports)]
                use super::*;

                #[test]
                fn cpu_reference() {
                    let $engine = $crate::Engine::CpuReference;
                    $body
                }

                #[test]
                fn wgpu() {
                    let $engine = $crate::Engine::Wgpu($crate::testing::shared_gpu());
                    $body
                }
            }
        )*
    };
}

/// Runs a case on each Burn device the fused ops have an implementation for: `flex` (the plain-Burn path)
/// and `wgpu` (our WGSL kernels; lavapipe where there is no GPU). `$device` is a `burn::tensor::Device`.
#[macro_export]
macro_rules! burn_device_tests {
    ($(fn $case:ident($device:ident) $body:block)*) => {
        $(
            mod $case {
                #[allow(unused_imports)]
                use super::*;

                #[test]
                fn flex() {
                    let $device = burn::tensor::Device::flex();
                    $body
                }

                #[test]
                fn wgpu() {
                    let $device = burn::tensor::Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
                    $body
                }
            }
        )*
    };
}

/// A tensor's values as f32 on the host (test helper; panics on a failed read).
pub fn host_values<const D: usize>(tensor: burn::tensor::Tensor<D>) -> Vec<f32> {
    tensor
        .try_into_vec_as::<f32>()
        .expect("reading a tensor back to the host")
}

/// Deterministic test frames: smooth gradients, a hard-edged square and hashed noise, so resizes see both
/// flat regions and edges. Same `seed` → same bytes.
pub fn synthetic_frames(frames: usize, height: usize, width: usize, seed: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(frames * height * width * 3);
    for f in 0..frames {
        for y in 0..height {
            for x in 0..width {
                for c in 0..3 {
                    let mut h = seed
                        ^ ((f as u64) << 48)
                        ^ ((y as u64) << 32)
                        ^ ((x as u64) << 8)
                        ^ c as u64;
                    h = h.wrapping_mul(0x9E37_79B9_7F4A_7C15);
                    h ^= h >> 29;
                    let noise = (h % 24) as i64 - 12;
                    let gradient =
                        ((x * 255) / width.max(1) + (y * 128) / height.max(1) + c * 40 + f * 17)
                            as i64;
                    let square =
                        if x > width / 4 && x < width / 2 && y > height / 3 && y < (2 * height) / 3
                        {
                            90
                        } else {
                            0
                        };
                    out.push((gradient + square + noise).rem_euclid(256) as u8);
                }
            }
        }
    }
    out
}
