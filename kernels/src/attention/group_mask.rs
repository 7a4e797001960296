//! The token-group layout of a masked attention: a group per token and a group-permission matrix, checked
//! (every row has an allowed key), with the 16 × 16 tile classes the kernels use to skip forbidden tiles.

use crate::error::{KernelError, Result};

pub const KERNEL: &str = "masked_attention";
/// Rows and keys per tile (the kernels' workgroup size).
pub const TILE: usize = 16;
/// Largest head dimension the kernels hold in registers.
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
