//! Launcher of `wgsl/vq_nearest.wgsl`.

use crate::error::{KernelError, Result};
use crate::harness::{Access, CommandBatch, DispatchGrid};
use crate::{Engine, GpuDevice};

pub const KERNEL: &str = "vq_nearest";
const SOURCE: &str = include_str!("../wgsl/vq_nearest.wgsl");
pub const MAX_DIM: usize = 128;

/// Nearest-code search of `rows × dim` vectors against a `codes × dim` codebook.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VqNearest {
    pub rows: usize,
    pub codes: usize,
    pub dim: usize,
}

/// The assignment of every row.
#[derive(Debug, Clone, PartialEq)]
pub struct Nearest {
    pub indices: Vec<u32>,
    /// `rows × dim`: the chosen code of each row.
    pub quantized: Vec<f32>,
    /// `||z_i − e_idx||²` per row.
    pub squared_error: Vec<f32>,
    /// `rows × codes` squared distances, when asked for.
    pub distances: Option<Vec<f32>>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    codes: u32,
    dim: u32,
    row_items: u32,
    write_distances: u32,
    pad: [u32; 3],
}

impl VqNearest {
    fn check(&self, z: &[f32], codebook: &[f32]) -> Result<()> {
        if self.rows == 0 || self.codes == 0 || self.dim == 0 {
            return Err(KernelError::invalid(KERNEL, "empty input or codebook"));
        }
        if self.dim > MAX_DIM {
            return Err(KernelError::invalid(
                KERNEL,
                format!("dimension {} exceeds {MAX_DIM}", self.dim),
            ));
        }
        if z.len() != self.rows * self.dim || codebook.len() != self.codes * self.dim {
            return Err(KernelError::invalid(
                KERNEL,
                "z or codebook does not match rows/codes × dim",
            ));
        }
        Ok(())
    }

    /// Assigns every row of `z` to its nearest code (ties: lowest index).
    pub fn run(
        &self,
        engine: Engine<'_>,
        z: &[f32],
        codebook: &[f32],
        with_distances: bool,
    ) -> Result<Nearest> {
        self.check(z, codebook)?;
        match engine {
            Engine::CpuReference => Ok(self.run_reference(z, codebook, with_distances)),
            Engine::Wgpu(gpu) => self.run_gpu(gpu, z, codebook, with_distances),
        }
    }

    fn run_gpu(
        &self,
        gpu: &GpuDevice,
        z: &[f32],
        codebook: &[f32],
        with_distances: bool,
    ) -> Result<Nearest> {
        let kernel = gpu.kernel(
            KERNEL,
            SOURCE,
            "main",
            &[
                Access::Uniform,
                Access::ReadOnly,
                Access::ReadOnly,
                Access::ReadWrite,
                Access::ReadWrite,
                Access::ReadWrite,
                Access::ReadWrite,
            ],
        )?;
        let grid = DispatchGrid::for_items(gpu, KERNEL, self.rows as u64, 64)?;
        let distance_bytes = if with_distances {
            (self.rows * self.codes * 4) as u64
        } else {
            4
        };
        if distance_bytes > gpu.max_binding_bytes()
            || (self.rows * self.dim * 4) as u64 > gpu.max_binding_bytes()
        {
            return Err(KernelError::invalid(
                KERNEL,
                "the batch exceeds the device's buffer limit; split it",
            ));
        }
        let params = gpu.uniform_from(
            "params",
            &Params {
                rows: self.rows as u32,
                codes: self.codes as u32,
                dim: self.dim as u32,
                row_items: grid.row_items,
                write_distances: u32::from(with_distances),
                pad: [0; 3],
            },
        );
        let (zb, cb) = (
            gpu.storage_from("z", z),
            gpu.storage_from("codebook", codebook),
        );
        let indices = gpu.storage_output("indices", (self.rows * 4) as u64);
        let quantized = gpu.storage_output("quantized", (self.rows * self.dim * 4) as u64);
        let error = gpu.storage_output("squared_error", (self.rows * 4) as u64);
        let distances = gpu.storage_output("distances", distance_bytes);
        let mut commands = CommandBatch::new(gpu, KERNEL);
        commands.record(
            &kernel,
            &[&params, &zb, &cb, &indices, &quantized, &error, &distances],
            grid,
        )?;
        commands.submit()?;
        Ok(Nearest {
            indices: gpu.read_back(KERNEL, &indices, self.rows)?,
            quantized: gpu.read_back(KERNEL, &quantized, self.rows * self.dim)?,
            squared_error: gpu.read_back(KERNEL, &error, self.rows)?,
            distances: if with_distances {
                Some(gpu.read_back(KERNEL, &distances, self.rows * self.codes)?)
            } else {
                None
            },
        })
    }
}
