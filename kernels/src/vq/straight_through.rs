//! VQ-VAE quantisation in Burn around the fused nearest-code op: the straight-through estimator
//! `z + sg(q − z)` (downstream gradients pass to z unchanged, none to the codebook), the codebook loss
//! `mean((sg[z] − e)²)` (trains the codebook) and the commitment loss `mean((z − sg[e])²)` (trains the
//! encoder), with `e = codebook[idx]` gathered so the codebook loss reaches the chosen codes.

use burn::tensor::{Int, Tensor};

use super::nearest::KERNEL;
use super::nearest_op::{nearest_codes, nearest_codes_grouped};
use crate::error::{KernelError, Result};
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
    Ok(around_nearest(
        z,
        codebook,
        nearest.indices,
        nearest.quantized,
        nearest.squared_error,
    ))
}

/// [`vector_quantize`] of several `(z [N, D], codebook [K, D])` pairs of one shape (LWVQ's modalities), the
/// nearest codes of all of them found in one dispatch; each pair's result is what `vector_quantize` gives
/// it.
pub fn vector_quantize_grouped(pairs: Vec<(Tensor<2>, Tensor<2>)>) -> Result<Vec<VectorQuantized>> {
    let Some((first_z, first_book)) = pairs.first() else {
        return Ok(Vec::new());
    };
    let ([n, d], [k, _]) = (first_z.dims(), first_book.dims());
    if let Some((z, book)) = pairs
        .iter()
        .find(|(z, book)| z.dims() != [n, d] || book.dims() != [k, d])
    {
        return Err(KernelError::invalid(
            KERNEL,
            format!(
                "grouped quantisation needs one shape: {:?} against {:?}, then {:?} against {:?}",
                [n, d],
                [k, d],
                z.dims(),
                book.dims()
            ),
        ));
    }
    let stack = |parts: Vec<Tensor<2>>| -> Tensor<3> {
        Tensor::stack(parts.into_iter().map(|t| t.detach()).collect(), 0)
    };
    let nearest = nearest_codes_grouped(
        stack(pairs.iter().map(|(z, _)| z.clone()).collect()),
        stack(pairs.iter().map(|(_, book)| book.clone()).collect()),
        false,
    )?;
    Ok(pairs
        .into_iter()
        .enumerate()
        .map(|(g, (z, codebook))| {
            let rows = g * n..(g + 1) * n;
            around_nearest(
                z,
                codebook,
                nearest.indices.clone().slice(rows.clone()),
                nearest.quantized.clone().slice(rows.clone()),
                nearest.squared_error.clone().slice(rows),
            )
        })
        .collect())
}

/// The straight-through estimator and the losses around one assignment.
fn around_nearest(
    z: Tensor<2>,
    codebook: Tensor<2>,
    indices: Tensor<1, Int>,
    quantized: Tensor<2>,
    squared_error: Tensor<1>,
) -> VectorQuantized {
    let chosen = codebook.select(0, indices.clone());
    let codebook_loss = mean_all((z.clone().detach() - chosen.clone()).powi_scalar(2));
    let commitment_loss = mean_all((z.clone() - chosen.detach()).powi_scalar(2));
    let straight_through = z.clone() + (quantized - z.detach());
    VectorQuantized {
        straight_through,
        indices,
        codebook_loss,
        commitment_loss,
        squared_error,
    }
}
