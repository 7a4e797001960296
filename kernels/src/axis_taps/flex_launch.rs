//! The tap sum on Flex: the host kernel on the tensor's f32 storage, or plain Burn for other float types.

use burn::backend::ops::FloatTensorOps;
use burn::backend::{tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;

use super::op::{AxisTapsBackend, TapTable};
use super::{host_kernel, plain_burn};

impl AxisTapsBackend for Flex {
    fn apply_axis_taps(x: FloatTensor<Self>, table: TapTable) -> FloatTensor<Self> {
        let contiguous = x.to_contiguous();
        let Some(values) = contiguous.as_slice::<f32>() else {
            return plain_burn::apply::<Self>(x, &table);
        };
        let mut dims = contiguous.shape().as_slice().to_vec();
        let inner = dims[table.axis + 1..].iter().product::<usize>();
        let out = host_kernel::apply(values, dims[table.axis], inner, &table);
        dims[table.axis] = table.output_len;
        Self::float_from_data(TensorData::new(out, dims), &contiguous.device())
    }
}
