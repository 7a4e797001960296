//! The tap sum in plain Burn primitive ops, for any backend: per tap, the gathered slice times its
//! weights, added to the running sum in tap order.

use burn::backend::{
    get_or_init_device_settings, tensor::FloatTensor, Backend, Shape, TensorMetadata,
};
use burn::tensor::TensorData;
use deltavla_core::taps::AxisTaps;

pub(crate) fn apply<B: Backend>(
    x: FloatTensor<B>,
    axis: usize,
    table: &AxisTaps<f32>,
) -> FloatTensor<B> {
    let device = x.device();
    let rank = x.shape().num_dims();
    let int_dtype = get_or_init_device_settings::<B>(&device).int_dtype;
    let mut weight_shape = vec![1usize; rank];
    weight_shape[axis] = table.output_len;
    let mut sum: Option<FloatTensor<B>> = None;
    for t in 0..table.taps {
        let column = |o: usize| o * table.taps + t;
        let index: Vec<i64> = (0..table.output_len)
            .map(|o| table.index[column(o)] as i64)
            .collect();
        let weight: Vec<f32> = (0..table.output_len)
            .map(|o| table.weight[column(o)])
            .collect();
        let index = B::int_from_data(
            TensorData::new(index, [table.output_len]).convert_dtype(int_dtype.into()),
            &device,
        );
        let weight = B::float_from_data(
            TensorData::new(weight, Shape::from(weight_shape.clone())),
            &device,
        );
        let term = B::float_mul(B::float_select(x.clone(), axis, index), weight);
        sum = Some(match sum {
            None => term,
            Some(sum) => B::float_add(sum, term),
        });
    }
    sum.unwrap_or(x)
}
