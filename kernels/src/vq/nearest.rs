//! The nearest-code search on host slices (the CPU reference, `nearest_reference.rs`), and the limits the
//! WGSL kernel shares with it. The kernel itself runs as a Burn op (`nearest_op.rs`).

use crate::error::{KernelError, Result};

pub const KERNEL: &str = "vq_nearest";
/// Largest code dimension the kernel holds in registers.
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

    /// Assigns every row of `z` to its nearest code (ties: lowest index), on the host in f64.
    pub fn run(&self, z: &[f32], codebook: &[f32], with_distances: bool) -> Result<Nearest> {
        self.check(z, codebook)?;
        Ok(self.run_reference(z, codebook, with_distances))
    }
}
