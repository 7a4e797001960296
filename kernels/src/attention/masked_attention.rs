//! Launcher of `wgsl/masked_attention.wgsl` and the types shared with the CPU reference.

use crate::device::GpuDevice;
use crate::error::{KernelError, Result};
use crate::harness::{Access, CommandBatch, DispatchGrid};
use crate::Engine;

pub const KERNEL: &str = "masked_attention";
const SOURCE: &str = include_str!("../wgsl/masked_attention.wgsl");
/// Rows and keys per tile (the kernels' workgroup size).
pub const TILE: usize = 16;
pub const MAX_DIM: usize = 128;

/// Which query token may attend to which key token: `allowed[g(i) · groups + g(j)]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupMask {
    pub group_of: Vec<u32>,
    pub groups: usize,
    pub allowed: Vec<bool>,
}

impl GroupMask {
    /// Contiguous groups of the given sizes (the layout ΔVLA's sequences have).
    pub fn from_sizes(sizes: &[usize], allowed: Vec<bool>) -> Result<GroupMask> {
        let group_of = sizes
            .iter()
            .enumerate()
            .flat_map(|(g, &n)| std::iter::repeat_n(g as u32, n))
            .collect();
        let mask = GroupMask {
            group_of,
            groups: sizes.len(),
            allowed,
        };
        mask.check()?;
        Ok(mask)
    }

    pub fn seq(&self) -> usize {
        self.group_of.len()
    }

    pub fn allows(&self, i: usize, j: usize) -> bool {
        self.allowed[self.group_of[i] as usize * self.groups + self.group_of[j] as usize]
    }

    /// Rows with no allowed key would give a softmax over nothing (NaN): they are an error.
    pub fn check(&self) -> Result<()> {
        if self.allowed.len() != self.groups * self.groups {
            return Err(KernelError::invalid(
                KERNEL,
                format!(
                    "allowed has {} entries for {} groups",
                    self.allowed.len(),
                    self.groups
                ),
            ));
        }
        if let Some(&g) = self.group_of.iter().find(|&&g| g as usize >= self.groups) {
            return Err(KernelError::invalid(
                KERNEL,
                format!("token group {g} is outside the {} groups", self.groups),
            ));
        }
        let mut present = vec![false; self.groups];
        for &g in &self.group_of {
            present[g as usize] = true;
        }
        for (g, _) in present.iter().enumerate().filter(|(_, &p)| p) {
            if !(0..self.groups).any(|h| present[h] && self.allowed[g * self.groups + h]) {
                return Err(KernelError::invalid(KERNEL, format!("tokens of group {g} may attend to no key: rows with no allowed key are not supported")));
            }
        }
        Ok(())
    }

    /// Per 16 × 16 tile of the score matrix: 0 = nothing allowed, 1 = everything allowed, 2 = mixed.
    pub fn tile_classes(&self) -> Vec<u32> {
        let s = self.seq();
        let tiles = s.div_ceil(TILE);
        let mut classes = Vec::with_capacity(tiles * tiles);
        for qt in 0..tiles {
            for kt in 0..tiles {
                let (mut any, mut all) = (false, true);
                for i in qt * TILE..((qt + 1) * TILE).min(s) {
                    for j in kt * TILE..((kt + 1) * TILE).min(s) {
                        let a = self.allows(i, j);
                        any |= a;
                        all &= a;
                    }
                }
                classes.push(if !any {
                    0
                } else if all {
                    1
                } else {
                    2
                });
            }
        }
        classes
    }

    /// Fraction of score tiles the kernels skip.
    pub fn skipped_tile_fraction(&self) -> f64 {
        let classes = self.tile_classes();
        classes.iter().filter(|&&c| c == 0).count() as f64 / classes.len().max(1) as f64
    }
}

/// `[batch_heads, seq, dim]` (batch and heads flattened).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionShape {
    pub batch_heads: usize,
    pub seq: usize,
    pub dim: usize,
}

impl AttentionShape {
    pub fn len(&self) -> usize {
        self.batch_heads * self.seq * self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Gradients {
    pub dq: Vec<f32>,
    pub dk: Vec<f32>,
    pub dv: Vec<f32>,
}

/// Softmax attention `softmax(q kᵀ · scale + mask) v` with a group mask.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskedAttention {
    pub mask: GroupMask,
    pub scale: f32,
}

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
    pad: u32,
}

const BINDINGS: [Access; 12] = [
    Access::Uniform,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadOnly,
    Access::ReadWrite,
    Access::ReadWrite,
    Access::ReadWrite,
    Access::ReadWrite,
];

impl MaskedAttention {
    /// The usual scale `1 / sqrt(dim)`.
    pub fn new(mask: GroupMask, dim: usize) -> Self {
        MaskedAttention {
            mask,
            scale: 1.0 / (dim as f32).sqrt(),
        }
    }

    pub(crate) fn check(&self, shape: AttentionShape, tensors: &[&[f32]]) -> Result<()> {
        self.mask.check()?;
        if shape.is_empty() {
            return Err(KernelError::invalid(KERNEL, "empty input"));
        }
        if shape.seq != self.mask.seq() {
            return Err(KernelError::invalid(
                KERNEL,
                format!(
                    "sequence length {} but the mask covers {} tokens",
                    shape.seq,
                    self.mask.seq()
                ),
            ));
        }
        if shape.dim > MAX_DIM {
            return Err(KernelError::invalid(
                KERNEL,
                format!("head dimension {} exceeds {MAX_DIM}", shape.dim),
            ));
        }
        if let Some(t) = tensors.iter().find(|t| t.len() != shape.len()) {
            return Err(KernelError::invalid(
                KERNEL,
                format!(
                    "a tensor has {} values, the shape needs {}",
                    t.len(),
                    shape.len()
                ),
            ));
        }
        Ok(())
    }

    /// Output `[BH, S, D]` and the natural-log log-sum-exp of each row `[BH, S]`.
    pub fn forward(
        &self,
        engine: Engine<'_>,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        self.check(shape, &[q, k, v])?;
        match engine {
            Engine::CpuReference => Ok(self.forward_reference(shape, q, k, v)),
            Engine::Wgpu(gpu) => self.forward_gpu(gpu, shape, q, k, v),
        }
    }

    /// Gradients of `sum(out · dout)` with respect to q, k and v, from the forward pass's out and lse.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        engine: Engine<'_>,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        out: &[f32],
        lse: &[f32],
        dout: &[f32],
    ) -> Result<Gradients> {
        self.check(shape, &[q, k, v, out, dout])?;
        if lse.len() != shape.batch_heads * shape.seq {
            return Err(KernelError::invalid(
                KERNEL,
                "lse must have one value per row",
            ));
        }
        match engine {
            Engine::CpuReference => Ok(self.backward_reference(shape, q, k, v, lse, dout, out)),
            Engine::Wgpu(gpu) => self.backward_gpu(gpu, shape, q, k, v, out, lse, dout),
        }
    }

    fn params(
        &self,
        gpu: &GpuDevice,
        shape: AttentionShape,
    ) -> Result<(Params, DispatchGrid, DispatchGrid)> {
        let tiles = shape.seq.div_ceil(TILE);
        let max = gpu.limits.max_compute_workgroups_per_dimension as usize;
        if tiles > max || shape.batch_heads > max {
            return Err(KernelError::invalid(
                KERNEL,
                format!(
                    "{} tiles × {} batch·heads exceed the dispatch limit {max}",
                    tiles, shape.batch_heads
                ),
            ));
        }
        let rows = (shape.batch_heads * shape.seq) as u64;
        let delta_grid = DispatchGrid::for_items(gpu, KERNEL, rows, 64)?;
        let tile_grid = DispatchGrid {
            x: tiles as u32,
            y: shape.batch_heads as u32,
            row_items: 0,
        };
        Ok((
            Params {
                seq: shape.seq as u32,
                dim: shape.dim as u32,
                tiles: tiles as u32,
                groups: self.mask.groups as u32,
                scale: self.scale,
                rows: rows as u32,
                row_items: delta_grid.row_items,
                pad: 0,
            },
            tile_grid,
            delta_grid,
        ))
    }

    fn mask_buffers(&self, gpu: &GpuDevice) -> [wgpu::Buffer; 3] {
        let allowed: Vec<u32> = self.mask.allowed.iter().map(|&a| u32::from(a)).collect();
        [
            gpu.storage_from("group_of", &self.mask.group_of),
            gpu.storage_from("allowed", &allowed),
            gpu.storage_from("tile_class", &self.mask.tile_classes()),
        ]
    }

    fn forward_gpu(
        &self,
        gpu: &GpuDevice,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let forward = gpu.kernel("masked_attention.forward", SOURCE, "forward", &BINDINGS)?;
        let (params, grid, _) = self.params(gpu, shape)?;
        let uniform = gpu.uniform_from("params", &params);
        let [group_of, allowed, classes] = self.mask_buffers(gpu);
        let (qb, kb, vb) = (
            gpu.storage_from("q", q),
            gpu.storage_from("k", k),
            gpu.storage_from("v", v),
        );
        // Bindings the forward entry point does not use still need (distinct) buffers.
        let (unused_dout, unused_delta, unused_b) = (
            gpu.storage_output("unused", 4),
            gpu.storage_output("unused", 4),
            gpu.storage_output("unused", 4),
        );
        let lse = gpu.storage_output("lse", (shape.batch_heads * shape.seq * 4) as u64);
        let out = gpu.storage_output("out", (shape.len() * 4) as u64);
        let mut commands = CommandBatch::new(gpu, KERNEL);
        commands.record(
            &forward,
            &[
                &uniform,
                &qb,
                &kb,
                &vb,
                &group_of,
                &allowed,
                &classes,
                &unused_dout,
                &lse,
                &unused_delta,
                &out,
                &unused_b,
            ],
            grid,
        )?;
        commands.submit()?;
        Ok((
            gpu.read_back(KERNEL, &out, shape.len())?,
            gpu.read_back(KERNEL, &lse, shape.batch_heads * shape.seq)?,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn backward_gpu(
        &self,
        gpu: &GpuDevice,
        shape: AttentionShape,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        out: &[f32],
        lse: &[f32],
        dout: &[f32],
    ) -> Result<Gradients> {
        let delta_kernel =
            gpu.kernel("masked_attention.row_delta", SOURCE, "row_delta", &BINDINGS)?;
        let dq_kernel = gpu.kernel(
            "masked_attention.backward_dq",
            SOURCE,
            "backward_dq",
            &BINDINGS,
        )?;
        let dkdv_kernel = gpu.kernel(
            "masked_attention.backward_dkdv",
            SOURCE,
            "backward_dkdv",
            &BINDINGS,
        )?;
        let (params, grid, delta_grid) = self.params(gpu, shape)?;
        let uniform = gpu.uniform_from("params", &params);
        let [group_of, allowed, classes] = self.mask_buffers(gpu);
        let (qb, kb, vb) = (
            gpu.storage_from("q", q),
            gpu.storage_from("k", k),
            gpu.storage_from("v", v),
        );
        let (outb, doutb) = (gpu.storage_from("out", out), gpu.storage_from("dout", dout));
        let lseb = gpu.storage_from_writable("lse", lse);
        let rows = (shape.batch_heads * shape.seq * 4) as u64;
        let delta = gpu.storage_output("delta", rows);
        let bytes = (shape.len() * 4) as u64;
        let (dq, dk, dv) = (
            gpu.storage_output("dq", bytes),
            gpu.storage_output("dk", bytes),
            gpu.storage_output("dv", bytes),
        );
        let (unused_a, unused_b) = (
            gpu.storage_output("unused", 4),
            gpu.storage_output("unused", 4),
        );
        let mut commands = CommandBatch::new(gpu, KERNEL);
        commands.record(
            &delta_kernel,
            &[
                &uniform, &qb, &kb, &vb, &group_of, &allowed, &classes, &doutb, &lseb, &delta,
                &unused_a, &outb,
            ],
            delta_grid,
        )?;
        commands.record(
            &dq_kernel,
            &[
                &uniform, &qb, &kb, &vb, &group_of, &allowed, &classes, &doutb, &lseb, &delta, &dq,
                &unused_b,
            ],
            grid,
        )?;
        commands.record(
            &dkdv_kernel,
            &[
                &uniform, &qb, &kb, &vb, &group_of, &allowed, &classes, &doutb, &lseb, &delta, &dk,
                &dv,
            ],
            grid,
        )?;
        commands.submit()?;
        Ok(Gradients {
            dq: gpu.read_back(KERNEL, &dq, shape.len())?,
            dk: gpu.read_back(KERNEL, &dk, shape.len())?,
            dv: gpu.read_back(KERNEL, &dv, shape.len())?,
        })
    }
}
