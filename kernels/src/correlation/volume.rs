//! The correlation volume's contract, shared by the kernel, the plain-Burn path and the CPU reference:
//! shapes, the support offsets and their order, and the limits of the WGSL kernel.

use crate::error::{KernelError, Result};

pub const KERNEL: &str = "correlation_volume";
/// Largest support radius the kernel takes (CoTracker3 uses 3): one invocation per `(2r+1)²` output block
/// in a 64-wide workgroup.
pub const MAX_RADIUS: usize = 3;
/// Most feature channels the kernel sums (CoTracker3's maps have 128). Each of its invocations walks every
/// channel, and lavapipe ends all of an invocation's loops once they have run 65,535 iterations together,
/// silently: 32,768 channels were still right there, 70,000 gave volumes off by more than their scale.
pub const MAX_CHANNELS: usize = 16_384;

/// The `(2r+1)²` support offsets `(x, y)`, x-major: offset `k` is `(k / (2r+1) − r, k % (2r+1) − r)`, the
/// order CoTracker3's support grid has.
pub fn support_offsets(radius: usize) -> Vec<[f32; 2]> {
    let side = 2 * radius + 1;
    (0..side * side)
        .map(|k| {
            [
                (k / side) as f32 - radius as f32,
                (k % side) as f32 - radius as f32,
            ]
        })
        .collect()
}

/// One correlation-volume problem: `batch · frames_per_batch` feature maps of `channels × height × width`,
/// `points` queries per batch element, support radius `radius`.
///
/// Inputs: maps `[M, C, H, W]` (M = batch · frames_per_batch, batch-major), centres `[M, N, 2]` (x, y in
/// feature pixels of that map), support `[B, N, C, (2r+1)²]` (each query's own patch). Output
/// `[M, N, (2r+1)⁴]`: entry `i · (2r+1)² + j` is `Σ_c sample(maps[m, c], centre + offset_i) · support[b, n, c, j]`
/// with `b = m / frames_per_batch` and bilinear sampling on `align_corners=True` pixel coordinates clamped
/// to the border (`grid_sample` with border padding).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CorrelationVolume {
    pub batch: usize,
    pub frames_per_batch: usize,
    pub points: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub radius: usize,
}

impl CorrelationVolume {
    pub fn side(&self) -> usize {
        2 * self.radius + 1
    }

    pub fn patch(&self) -> usize {
        self.side() * self.side()
    }

    pub fn frames(&self) -> usize {
        self.batch * self.frames_per_batch
    }

    pub fn output_len(&self) -> usize {
        self.frames() * self.points * self.patch() * self.patch()
    }

    /// The problem maps `[M, C, H, W]` and support `[B, N, C, (2r+1)²]` describe, unchecked (the backends'
    /// launchers, after [`CorrelationVolume::from_shapes`] has accepted the shapes).
    pub(crate) fn from_dims(maps: [usize; 4], support: [usize; 4], radius: usize) -> Self {
        let [m, c, h, w] = maps;
        let [b, n, _, _] = support;
        CorrelationVolume {
            batch: b,
            frames_per_batch: m.checked_div(b).unwrap_or(0),
            points: n,
            channels: c,
            height: h,
            width: w,
            radius,
        }
    }

    /// The problem these tensor shapes describe, or why they do not fit together.
    pub fn from_shapes(
        maps: [usize; 4],
        centres: [usize; 3],
        support: [usize; 4],
        radius: usize,
    ) -> Result<Self> {
        let [m, c, h, w] = maps;
        let [b, n, cs, r2] = support;
        let spec = Self::from_dims(maps, support, radius);
        let fail = |reason: String| Err(KernelError::invalid(KERNEL, reason));
        if radius > MAX_RADIUS {
            return fail(format!("support radius {radius} exceeds {MAX_RADIUS}"));
        }
        if [m, c, h, w, b, n].contains(&0) {
            return fail(format!(
                "empty input: maps {maps:?}, centres {centres:?}, support {support:?}"
            ));
        }
        if c > MAX_CHANNELS {
            return fail(format!("{c} channels exceed {MAX_CHANNELS}"));
        }
        if m % b != 0 {
            return fail(format!(
                "{m} feature maps do not split into {b} batch elements"
            ));
        }
        if centres != [m, n, 2] {
            return fail(format!(
                "centres have shape {centres:?}, expected [{m}, {n}, 2]"
            ));
        }
        if cs != c || r2 != spec.patch() {
            return fail(format!(
                "support has shape {support:?}, expected [{b}, {n}, {c}, {}]",
                spec.patch()
            ));
        }
        if spec.output_len() > u32::MAX as usize || m * c * h * w > u32::MAX as usize {
            return fail("input or output exceeds 2³² elements".to_string());
        }
        Ok(spec)
    }

    /// The volume on the host from flat slices in the layouts above (the f64 CPU reference).
    pub fn run(&self, maps: &[f32], centres: &[f32], support: &[f32]) -> Result<Vec<f32>> {
        let checked = Self::from_shapes(
            [self.frames(), self.channels, self.height, self.width],
            [self.frames(), self.points, 2],
            [self.batch, self.points, self.channels, self.patch()],
            self.radius,
        )?;
        let expected = [
            (
                "maps",
                maps.len(),
                self.frames() * self.channels * self.height * self.width,
            ),
            ("centres", centres.len(), self.frames() * self.points * 2),
            (
                "support",
                support.len(),
                self.batch * self.points * self.channels * self.patch(),
            ),
        ];
        for (name, got, want) in expected {
            if got != want {
                return Err(KernelError::invalid(
                    KERNEL,
                    format!("{name} has {got} values, expected {want}"),
                ));
            }
        }
        Ok(checked.run_reference(maps, centres, support))
    }
}
