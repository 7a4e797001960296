//! The correlation volume on Flex: the host kernel straight on the tensors' f32 storage (Flex tensors live
//! in host memory), or the plain-Burn formulation for other float types.

use burn::backend::{ops::FloatTensorOps, tensor::FloatTensor, Flex, TensorMetadata};
use burn::tensor::TensorData;

use super::volume::CorrelationVolume;
use super::volume_op::CorrelationBackend;
use super::{host_kernel, plain_burn};

impl CorrelationBackend for Flex {
    fn correlation_volume(
        maps: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        support: FloatTensor<Self>,
        radius: usize,
    ) -> FloatTensor<Self> {
        let (maps_c, centres_c, support_c) = (
            maps.to_contiguous(),
            centres.to_contiguous(),
            support.to_contiguous(),
        );
        let slices = (
            maps_c.as_slice::<f32>(),
            centres_c.as_slice::<f32>(),
            support_c.as_slice::<f32>(),
        );
        let (Some(m), Some(c), Some(s)) = slices else {
            return plain_burn::volume::<Self>(maps, centres, support, radius);
        };
        let dims4 = |shape: burn::tensor::Shape| [shape[0], shape[1], shape[2], shape[3]];
        let spec =
            CorrelationVolume::from_dims(dims4(maps_c.shape()), dims4(support_c.shape()), radius);
        let out = host_kernel::volume(&spec, m, c, s);
        let shape = [spec.frames(), spec.points, spec.patch() * spec.patch()];
        Self::float_from_data(TensorData::new(out, shape), &maps_c.device())
    }
}
