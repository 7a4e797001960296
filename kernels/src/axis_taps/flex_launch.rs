//! The tap sum on Flex: the host kernel on the tensor's f32 storage, or plain Burn for other float types.

use burn::backend::ops::FloatTensorOps;
use burn::backend::{tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;

use deltavla_core::taps::AxisTaps;

use super::op::AxisTapsBackend;
use super::{host_kernel, plain_burn};

impl AxisTapsBackend for Flex {
    fn apply_axis_taps(
        x: FloatTensor<Self>,
        axis: usize,
        taps: AxisTaps<f32>,
    ) -> FloatTensor<Self> {
        let contiguous = x.to_contiguous();
        let Some(values) = contiguous.as_slice::<f32>() else {
            return plain_burn::apply::<Self>(x, axis, &taps);
        };
        let mut dims = contiguous.shape().as_slice().to_vec();
        let inner = dims[axis + 1..].iter().product::<usize>();
        let out = host_kernel::apply(values, inner, &taps);
        dims[axis] = taps.output_len;
        Self::float_from_data(TensorData::new(out, dims), &contiguous.device())
    }
}
