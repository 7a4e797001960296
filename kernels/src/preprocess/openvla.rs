//! OpenVLA's image processor (`PrismaticImageProcessor`, `resize-naive`): the picture resized to the
//! model's square size with Pillow's 8-bit `BICUBIC` (torchvision's `Resize` on a PIL image, the
//! interpolation timm's data config gives both featurizers), `ToTensor` (x / 255), then normalised twice —
//! ImageNet's mean/std for DINOv2 (channels 0–2), 0.5/0.5 for SigLIP (3–5) — and stacked to six channels.
//! GPU launcher here; the CPU reference is in `openvla_reference.rs`; the resize is `pil_resize.rs`.

use super::pil_resize::PilResize;
use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::harness::{Access, DispatchGrid};
use crate::planar::PlanarBatch;
use crate::taps::pil_bicubic;
use crate::{Engine, GpuDevice};

pub const KERNEL: &str = "openvla_preprocess";
/// DINOv2's input statistics (ImageNet's), channels 0–2 of `pixel_values`.
pub const DINO_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const DINO_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// SigLIP's, channels 3–5.
pub const SIGLIP_MEAN: [f32; 3] = [0.5; 3];
pub const SIGLIP_STD: [f32; 3] = [0.5; 3];
const NORMALIZE_SOURCE: &str = include_str!("../wgsl/openvla_normalize.wgsl");
const WORKGROUP: u32 = 64;

/// The processor at one model size (224 for openvla-7b).
#[derive(Debug, Clone, PartialEq)]
pub struct OpenvlaPreprocess {
    pub size: usize,
}

/// Both results: the resized picture and OpenVLA's `pixel_values`.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenvlaPreprocessed {
    /// `[frames, size, size, 3]` u8 RGB.
    pub resized: Vec<u8>,
    /// `[frames, 6, size, size]` f32.
    pub tensor: PlanarBatch,
}

/// Channel `c` (0–5) of `pixel_values` for a resized byte `v`, in f32 as torchvision computes it.
pub fn pixel_value(v: u8, c: usize) -> f32 {
    let x = f32::from(v) / 255.0;
    if c < 3 {
        (x - DINO_MEAN[c]) / DINO_STD[c]
    } else {
        (x - SIGLIP_MEAN[c - 3]) / SIGLIP_STD[c - 3]
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NormalizeParams {
    items: u32,
    row_items: u32,
    size: u32,
    pad: u32,
    dino_mean: [f32; 4],
    dino_std: [f32; 4],
    siglip_mean: [f32; 4],
    siglip_std: [f32; 4],
}

fn four(v: [f32; 3], last: f32) -> [f32; 4] {
    [v[0], v[1], v[2], last]
}

impl OpenvlaPreprocess {
    pub fn new(size: usize) -> Self {
        OpenvlaPreprocess { size }
    }

    pub(crate) fn resize(&self, batch: &FrameBatch<'_>) -> Result<PilResize> {
        if self.size == 0 {
            return Err(KernelError::invalid(
                KERNEL,
                "the model size must be positive",
            ));
        }
        Ok(PilResize {
            rows: pil_bicubic(batch.height, self.size),
            cols: pil_bicubic(batch.width, self.size),
        })
    }

    /// One HWC RGB picture resized to `size`² on the CPU (HWC u8, the processor's resize alone, bit for bit
    /// what the GPU launcher and Pillow make): the trainer's loader resizes frames with it.
    pub fn resize_rgb(&self, rgb: &[u8], height: usize, width: usize) -> Result<Vec<u8>> {
        let batch = FrameBatch::new(KERNEL, 1, height, width, rgb)?;
        Ok(self.resize(&batch)?.reference(rgb))
    }

    pub fn run(&self, engine: Engine<'_>, batch: &FrameBatch<'_>) -> Result<OpenvlaPreprocessed> {
        let batch = &batch.validated(KERNEL)?;
        match engine {
            Engine::CpuReference => self.run_reference(batch),
            Engine::Wgpu(gpu) => self.run_gpu(gpu, batch, gpu.max_binding_bytes()),
        }
    }

    pub(crate) fn run_gpu(
        &self,
        gpu: &GpuDevice,
        batch: &FrameBatch<'_>,
        buffer_limit: u64,
    ) -> Result<OpenvlaPreprocessed> {
        let resize = self.resize(batch)?;
        let size = self.size;
        let normalize = gpu.kernel(
            "openvla_normalize",
            NORMALIZE_SOURCE,
            "main",
            &[Access::Uniform, Access::ReadOnly, Access::ReadWrite],
        )?;
        let (resized, floats) = resize.run_then(
            gpu,
            KERNEL,
            batch,
            buffer_limit,
            6 * size * size,
            |commands, n, small, planes| {
                let items = (n * size * size) as u64;
                let grid = DispatchGrid::for_items(gpu, KERNEL, items, WORKGROUP)?;
                let params = gpu.uniform_from(
                    "normalize.params",
                    &NormalizeParams {
                        items: items as u32,
                        row_items: grid.row_items,
                        size: size as u32,
                        pad: 0,
                        dino_mean: four(DINO_MEAN, 0.0),
                        dino_std: four(DINO_STD, 1.0),
                        siglip_mean: four(SIGLIP_MEAN, 0.0),
                        siglip_std: four(SIGLIP_STD, 1.0),
                    },
                );
                commands.record(&normalize, &[&params, small, planes], grid)
            },
        )?;
        let tensor = PlanarBatch {
            frames: batch.frames,
            channels: 6,
            height: size,
            width: size,
            data: floats,
        };
        Ok(OpenvlaPreprocessed { resized, tensor })
    }
}
