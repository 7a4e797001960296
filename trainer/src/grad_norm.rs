//! Global gradient-norm clipping, as `torch.nn.utils.clip_grad_norm_`: the L2 norm over *all* of a module's
//! gradients, and every gradient scaled by `max / norm` when the norm exceeds `max`. (Burn's own
//! `GradientClippingConfig::Norm` clips each parameter tensor by its own norm, which is a different rule.)

use burn::module::{ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::reduce::sum_all;

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: f64,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = self.grads.get::<D>(param.id) {
            self.sum += f64::from(sum_all(grad.powi_scalar(2)).into_scalar::<f32>());
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f64,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, grad.mul_scalar(self.factor));
        }
    }
}

/// The global L2 norm of `module`'s gradients in `grads`.
pub fn global_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    let mut visitor = SquaredNorm { grads, sum: 0.0 };
    module.visit(&mut visitor);
    visitor.sum.sqrt()
}

/// Scales the gradients so their global norm is at most `max_norm` (`max_norm <= 0`: no clipping).
/// Returns the norm before clipping, which the metrics log.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let norm = global_norm(module, grads);
    if max_norm > 0.0 && norm > max_norm {
        // The same small epsilon as PyTorch, so a zero norm never divides.
        let mut visitor = Scale {
            grads,
            factor: max_norm / (norm + 1e-6),
        };
        module.visit(&mut visitor);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    #[test]
    fn clipping_scales_the_global_norm_down_to_the_limit() {
        let device = Device::flex().autodiff();
        device.seed(3);
        let layer: Linear = LinearConfig::new(4, 3).init(&device);
        let x = Tensor::<2>::ones([2, 4], &device).mul_scalar(10.0);
        let loss = layer.forward(x).powi_scalar(2).sum();
        let mut grads = GradientsParams::from_grads(loss.backward(), &layer);
        let weight = grads.get::<2>(layer.weight.id).expect("weight grad");
        let bias = grads
            .get::<1>(layer.bias.as_ref().expect("bias").id)
            .expect("bias grad");
        let by_hand = (f64::from(weight.powi_scalar(2).sum().into_scalar::<f32>())
            + f64::from(bias.powi_scalar(2).sum().into_scalar::<f32>()))
        .sqrt();
        let before = clip_global_norm(&layer, &mut grads, 1.0);
        assert!(
            (before - by_hand).abs() < 1e-6 * by_hand,
            "{before} vs {by_hand}"
        );
        assert!(
            before > 1.0,
            "the test needs a norm above the limit, got {before}"
        );
        let after = global_norm(&layer, &grads);
        assert!((after - 1.0).abs() < 1e-4, "norm after clipping {after}");
        // Below the limit nothing changes.
        let unchanged = clip_global_norm(&layer, &mut grads, 10.0);
        assert!((unchanged - after).abs() < 1e-9);
        assert!((global_norm(&layer, &grads) - after).abs() < 1e-9);
    }
}
