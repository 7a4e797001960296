//! VQ-VAE quantisation in Burn around the fused nearest-code op: the straight-through estimator
//! `z + sg(q − z)` (downstream gradients pass to z unchanged, none to the codebook), the codebook loss
//! `mean((sg[z] − e)²)` (trains the codebook) and the commitment loss `mean((z − sg[e])²)` (trains the
//! encoder), with `e = codebook[idx]` gathered so the codebook loss reaches the chosen codes.

use burn::tensor::{Int, Tensor};

use super::nearest_op::nearest_codes;
use crate::error::Result;
use crate::reduce::mean_all;

/// One quantisation of `z [N, D]`.
#[derive(Debug, Clone)]
pub struct VectorQuantized {
    /// `[N, D]`: the chosen codes' values, with z's gradient.
    pub straight_through: Tensor<2>,
    pub indices: Tensor<1, Int>,
    /// `[1]` each; the VQ loss is `codebook + β · commitment`.
    pub codebook_loss: Tensor<1>,
    pub commitment_loss: Tensor<1>,
    /// `[N]`: `‖z_i − e_idx‖²` (detached), for dead-code resets.
    pub squared_error: Tensor<1>,
}

impl VectorQuantized {
    pub fn loss(&self, beta: f64) -> Tensor<1> {
        self.codebook_loss.clone() + self.commitment_loss.clone().mul_scalar(beta)
    }
}

pub fn vector_quantize(z: Tensor<2>, codebook: Tensor<2>) -> Result<VectorQuantized> {
    let nearest = nearest_codes(z.clone().detach(), codebook.clone().detach(), false)?;
    let chosen = codebook.select(0, nearest.indices.clone());
    let codebook_loss = mean_all((z.clone().detach() - chosen.clone()).powi_scalar(2));
    let commitment_loss = mean_all((z.clone() - chosen.detach()).powi_scalar(2));
    let straight_through = z.clone() + (nearest.quantized - z.detach());
    Ok(VectorQuantized {
        straight_through,
        indices: nearest.indices,
        codebook_loss,
        commitment_loss,
        squared_error: nearest.squared_error,
    })
}
